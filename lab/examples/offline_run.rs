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
use lab::resolve::{find_experiment, resolve, Overrides, PlantConfig};
use learner::offline::controller_from_policy;
use learner::protocol::Prepared;
use learner::{Controller, Dataset, Experiment, MeanChoice};
use std::path::PathBuf;
use std::time::Instant;

fn plant(config: &PlantConfig) -> Result<(Box<dyn Plant>, bus::CostFn)> {
    Ok(match config {
        PlantConfig::Valve(c) => {
            let p = sim_valve::plant::ValvePlant::new(c.clone(), 0)?;
            let cost = p.cost_fn();
            (Box::new(p), cost)
        }
        PlantConfig::Robotino(c) => {
            let p = sim_robotino::plant::RobotinoPlant::new((**c).clone(), 0)?;
            let cost = p.cost_fn();
            (Box::new(p), cost)
        }
    })
}

struct Phase<'a> {
    exp: &'a Experiment,
    plant: &'a PlantConfig,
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
    let first = resolve(&find_experiment(&name)?, &overrides)?;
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
        let second = resolve(&find_experiment(&then)?, &overrides)?;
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
