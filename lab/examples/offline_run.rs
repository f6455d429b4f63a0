//! An experiment's whole learning protocol in one process, without Zenoh:
//! the same experiment file and overrides as `lab run`, the same seeds,
//! the policy runner's episode policy, the learner's iteration, and the
//! plant behind the same [`bus::Plant`] trait, stepped in-line as the
//! plant node does in lockstep. For tuning an experiment quickly (two runs
//! fit on two cores) and for profiling the learner; `lab run` is the
//! product.
//!
//! ```sh
//! cargo run --release -p lab --example offline_run -- robotino-mug --seed 2 --mean identity
//! cargo run --release -p lab --example offline_run -- robotino-mug --then robotino-can --out /tmp/x
//! ```
//!
//! `--then B` continues as `lab run B --from <this run>`: B's learned
//! episodes only, from this run's transitions and last policy. `--out DIR`
//! writes `rollouts.json` (and `then-rollouts.json`) as `lab` does.

use anyhow::{bail, Context, Result};
use bus::{ActionBounds, ControllerParams, EpisodeMode, Plant, PolicyMsg, RolloutMsg};
use lab::resolve::{
    find_experiment, resolve, Overrides, PlantResolution, ResolveError, ResolvedPlant,
};
use learner::offline::controller_from_policy;
use learner::{
    derive_seed, improve, Dataset, Experiment, LearnConfig, LearnedController, MeanChoice, SeedUse,
};
use plant_spec::{FieldError, PlantView, ResolveOutput};
use policy_runner::policy::EpisodePolicy;
use std::path::PathBuf;
use std::time::Instant;

/// A plant behind the [`Plant`] trait and its per-state cost.
type Built = (Box<dyn Plant>, bus::CostFn);

/// The plants this example runs in-process, by `plant.binary`: each one's
/// own resolution (what its `resolve` subcommand prints) and construction
/// from its resolved settings. A new plant is one more row.
struct InProcessPlant {
    binary: &'static str,
    resolve: fn(&PlantView) -> Result<ResolveOutput, FieldError>,
    build: fn(&toml::Table) -> Result<Built>,
}

const PLANTS: &[InProcessPlant] = &[
    InProcessPlant {
        binary: "sim-valve",
        resolve: sim_valve::resolve_output,
        build: valve,
    },
    InProcessPlant {
        binary: "sim-robotino",
        resolve: sim_robotino::resolve_output,
        build: robotino,
    },
];

fn valve(settings: &toml::Table) -> Result<Built> {
    let config = sim_valve::resolve::config_from_settings(settings)?;
    let p = sim_valve::plant::ValvePlant::new(config, 0)?;
    let cost = p.cost_fn();
    Ok((Box::new(p), cost))
}

fn robotino(settings: &toml::Table) -> Result<Built> {
    let config = sim_robotino::resolve::config_from_settings(settings)?;
    let p = sim_robotino::plant::RobotinoPlant::new(config, 0)?;
    let cost = p.cost_fn();
    Ok((Box::new(p), cost))
}

fn entry(binary: &str) -> Option<&'static InProcessPlant> {
    PLANTS.iter().find(|p| p.binary == binary)
}

/// `lab`'s resolution with the plants of [`PLANTS`], in-process.
fn resolve_in_process(exp: &Experiment) -> Result<PlantResolution, ResolveError> {
    let Some(p) = entry(&exp.plant.binary) else {
        return Err(ResolveError::NoProgram {
            binary: exp.plant.binary.clone(),
            tried: PLANTS
                .iter()
                .map(|p| format!("{} (in-process)", p.binary))
                .collect(),
        });
    };
    Ok(((p.resolve)(&exp.plant_view())?, None))
}

fn plant(config: &ResolvedPlant) -> Result<(Box<dyn Plant>, bus::CostFn)> {
    let p = entry(config.binary())
        .with_context(|| format!("no in-process plant `{}`", config.binary()))?;
    (p.build)(config.settings())
}

fn rollout(
    plant: &mut dyn Plant,
    cost: &bus::CostFn,
    policy: &PolicyMsg,
    mode: EpisodeMode,
    horizon: u32,
    seed: u64,
) -> Result<RolloutMsg> {
    let bounds = plant.action_bounds();
    let p = EpisodePolicy::new(policy, mode, seed)?;
    let mut states = vec![plant.reset(seed)?];
    let mut actions = Vec::new();
    for step in 0..horizon {
        let x = states.last().cloned().unwrap_or_default();
        let u = bounds.clip(&p.action(step, &x)?);
        let out = plant.step(&u)?;
        actions.push(out.applied_action);
        states.push(out.observation);
    }
    let step_costs: Vec<f64> = states.iter().map(|x| cost(x)).collect();
    Ok(RolloutMsg {
        episode: 0,
        policy_version: policy.version,
        cost: step_costs.iter().sum(),
        states,
        actions_applied: actions,
        late_steps: 0,
        step_costs,
    })
}

struct Phase<'a> {
    exp: &'a Experiment,
    plant: &'a ResolvedPlant,
}

/// Runs `exp`'s episodes from `data` and `previous`; returns the rollouts
/// and the last policy.
fn run_phase(
    phase: &Phase<'_>,
    data: &mut Dataset,
    mut previous: Option<LearnedController>,
) -> Result<(Vec<RolloutMsg>, Option<PolicyMsg>)> {
    let exp = phase.exp;
    let config = LearnConfig::from_experiment(exp)?;
    let (mut plant, cost) = plant(phase.plant)?;
    let random = PolicyMsg {
        version: 0,
        controller: ControllerParams::Random {
            bounds: ActionBounds::symmetric(&exp.task.action_max),
        },
        u_max: exp.task.action_max.clone(),
    };
    let report = |index: u32, r: &RolloutMsg| {
        let score = phase.plant.success(&r.states);
        println!(
            "{} episode {index}: cost {:.3}, score {:?}",
            exp.name,
            r.cost,
            score.map(|(ok, s)| (ok, (s * 100.0).round() / 100.0))
        );
    };
    // One episode as the plant node runs it, scored, added to the data.
    let mut episode = |policy: &PolicyMsg,
                       mode: EpisodeMode,
                       index: u32,
                       data: &mut Dataset,
                       rollouts: &mut Vec<RolloutMsg>|
     -> Result<()> {
        let seed = derive_seed(exp.seed, SeedUse::Episode, u64::from(index));
        let horizon = exp.protocol.horizon_of(mode);
        let r = rollout(plant.as_mut(), &cost, policy, mode, horizon, seed)?;
        report(index, &r);
        data.add_rollout(&r)?;
        rollouts.push(r);
        Ok(())
    };
    let mut rollouts = Vec::new();
    let mut last = None;
    let mut index = 0u32;
    for _ in 0..exp.protocol.random_episodes {
        episode(&random, EpisodeMode::Random, index, data, &mut rollouts)?;
        index += 1;
    }
    for iteration in 0..exp.protocol.learn_episodes {
        let imp = improve(
            &config,
            data,
            previous.as_ref(),
            derive_seed(exp.seed, SeedUse::Train, u64::from(iteration)),
            derive_seed(exp.seed, SeedUse::Policy, u64::from(iteration)),
            &mut |_| {},
        )?;
        println!(
            "{} iteration {iteration}: nlml {:.2}, J {:.3} -> {:.3} ({}, {} line searches, {} evals), train {:.1} s, optimise {:.1} s",
            exp.name,
            imp.nlml,
            imp.initial_j,
            imp.predicted_j,
            imp.status,
            imp.iterations,
            imp.evals,
            imp.train_secs,
            imp.optimise_secs,
        );
        let policy = PolicyMsg {
            version: u64::from(iteration) + 1,
            controller: imp.controller.to_params(),
            u_max: exp.task.action_max.clone(),
        };
        episode(&policy, EpisodeMode::Policy, index, data, &mut rollouts)?;
        previous = Some(imp.controller);
        last = Some(policy);
        index += 1;
    }
    Ok((rollouts, last))
}

fn write(out: &Option<PathBuf>, file: &str, rollouts: &[RolloutMsg]) -> Result<()> {
    if let Some(dir) = out {
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join(file), serde_json::to_string_pretty(rollouts)?)?;
    }
    Ok(())
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let name = args
        .next()
        .context("usage: offline_run <experiment> [--seed N] [--mean M] [--then B] [--out DIR]")?;
    let mut overrides = Overrides::default();
    let (mut then, mut out) = (None, None);
    while let Some(flag) = args.next() {
        let value = args
            .next()
            .with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--seed" => overrides.seed = Some(value.parse().context("--seed")?),
            "--mean" => {
                overrides.mean = Some(match value.as_str() {
                    "linear" => MeanChoice::Linear,
                    "identity" => MeanChoice::Identity,
                    "zero" => MeanChoice::Zero,
                    other => bail!("--mean: unknown mean {other:?}"),
                })
            }
            "--then" => then = Some(value),
            "--out" => out = Some(PathBuf::from(value)),
            other => bail!("unknown flag {other:?}"),
        }
    }
    let t_run = Instant::now();
    let first = resolve(&find_experiment(&name)?, &overrides, &resolve_in_process)?;
    let exp = &first.experiment;
    let mut data = Dataset::new(exp.state_dim(), exp.action_dim());
    let phase = Phase {
        exp,
        plant: &first.plant,
    };
    let (rollouts, last) = run_phase(&phase, &mut data, None)?;
    write(&out, "rollouts.json", &rollouts)?;
    println!("{} wall {:.1} s", exp.name, t_run.elapsed().as_secs_f64());
    if let Some(then) = then {
        let t_then = Instant::now();
        let second = resolve(&find_experiment(&then)?, &overrides, &resolve_in_process)?;
        let mut exp2 = second.experiment.clone();
        exp2.protocol.random_episodes = 0;
        let warm = match &last {
            Some(p) => controller_from_policy(p, &exp2.task.action_max)?,
            None => None,
        };
        let phase = Phase {
            exp: &exp2,
            plant: &second.plant,
        };
        let (rollouts2, _) = run_phase(&phase, &mut data, warm)?;
        write(&out, "then-rollouts.json", &rollouts2)?;
        println!("{} wall {:.1} s", exp2.name, t_then.elapsed().as_secs_f64());
    }
    Ok(())
}
