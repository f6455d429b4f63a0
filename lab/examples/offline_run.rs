//! An experiment's whole learning protocol in one process, without Zenoh:
//! the same experiment file and overrides as `lab run`, the learner's own
//! protocol engine ([`learner::protocol::Protocol`]: the same episodes,
//! seeds, iterations and failure rule), the policy runner's episode
//! policy, and the plant behind the same [`bus::Plant`] trait, stepped
//! in-line as the plant node does in lockstep. For tuning an experiment quickly (two runs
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
use bus::{EpisodeMode, Plant, PolicyMsg, RolloutMsg};
use lab::inprocess::{self, Event};
use lab::resolve::{
    find_experiment, resolve, Overrides, PlantResolution, ResolveError, ResolvedPlant,
};
use learner::offline::controller_from_policy;
use learner::protocol::Prepared;
use learner::{Controller, Dataset, Experiment, MeanChoice};
use plant_spec::{FieldError, PlantView, ResolveOutput};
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

struct Phase<'a> {
    exp: &'a Experiment,
    plant: &'a ResolvedPlant,
}

/// Runs `exp`'s episodes from `data` and `previous` ([`lab::inprocess`]);
/// returns the rollouts, the last policy and the dataset.
fn run_phase(
    phase: &Phase<'_>,
    data: Dataset,
    previous: Option<Controller>,
) -> Result<(Vec<RolloutMsg>, Option<PolicyMsg>, Dataset)> {
    let exp = phase.exp;
    let (mut plant, cost) = plant(phase.plant)?;
    let start = Prepared {
        dataset: data,
        warm_start: previous,
        episode_offset: 0,
    };
    let mut report = |event: Event<'_>| {
        match event {
        Event::Episode { plan, rollout } => {
            let score = phase.plant.success(&rollout.states);
            println!(
                "{} episode {}: cost {:.3}, score {:?}",
                exp.name,
                plan.index,
                rollout.cost,
                score.map(|(ok, s)| (ok, (s * 100.0).round() / 100.0))
            );
        }
        Event::Learned {
            iteration,
            improvement: imp,
        } => println!(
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
        ),
        _ => {}
    }
    };
    let (outcome, data) = inprocess::run(exp, plant.as_mut(), &cost, start, &mut report)?;
    let last = outcome
        .episodes
        .last()
        .filter(|e| e.mode == EpisodeMode::Policy)
        .and_then(|e| {
            outcome
                .policies
                .iter()
                .find(|p| p.version == e.rollout.policy_version)
        })
        .cloned();
    let rollouts = outcome.episodes.into_iter().map(|e| e.rollout).collect();
    Ok((rollouts, last, data))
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
    let data = Dataset::new(exp.state_dim(), exp.action_dim());
    let phase = Phase {
        exp,
        plant: &first.plant,
    };
    let (rollouts, last, data) = run_phase(&phase, data, None)?;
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
        let (rollouts2, _, _) = run_phase(&phase, data, warm)?;
        write(&out, "then-rollouts.json", &rollouts2)?;
        println!("{} wall {:.1} s", exp2.name, t_then.elapsed().as_secs_f64());
    }
    Ok(())
}
