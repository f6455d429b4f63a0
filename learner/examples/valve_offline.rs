//! The valve experiment's learning protocol in one process, without the
//! bus: the same experiment file, seeds, runner policy evaluation and
//! learning iteration as `lab run valve`, with the valve simulated in-line.
//! For tuning an experiment quickly and for profiling the learner.
//!
//! ```sh
//! cargo run -p learner --example valve_offline -- experiments/valve.toml [seed]
//! ```

use bus::{ActionBounds, ControllerParams, EpisodeMode, PolicyMsg, RolloutMsg};
use learner::{derive_seed, improve, Dataset, Experiment, LearnConfig, Progress, SeedUse};
use policy_runner::policy::EpisodePolicy;
use sim_valve::{cost, episode_seed, success, Valve, ValveConfig, ValveState};
use std::time::Instant;

fn rollout(
    exp: &Experiment,
    policy: &PolicyMsg,
    mode: EpisodeMode,
    index: u32,
) -> Result<RolloutMsg, Box<dyn std::error::Error>> {
    let mut config = ValveConfig {
        horizon_steps: exp.protocol.horizon as usize,
        ..ValveConfig::default()
    };
    config.u_max_volts = exp.task.action_max[0];
    config.u_min_volts = -exp.task.action_max[0];
    let seed = derive_seed(exp.seed, SeedUse::Episode, u64::from(index));
    let mut valve = Valve::new(config.clone(), 0)?;
    valve.reseed(episode_seed(0, seed));
    let p = EpisodePolicy::new(policy, mode, seed)?;
    let mut states = vec![valve.reset().to_array().to_vec()];
    let mut actions = Vec::new();
    for t in 0..exp.protocol.horizon {
        let x = states.last().cloned().unwrap_or_default();
        let u = p.action(t, &x)?;
        let out = valve.step_slice(&u)?;
        actions.push(vec![out.applied_action]);
        states.push(out.observation.to_array().to_vec());
    }
    let step_costs: Vec<f64> = states
        .iter()
        .map(|x| cost(&config.cost, ValveState::new(x[0], x[1])))
        .collect();
    let alphas: Vec<f64> = states.iter().map(|x| x[0]).collect();
    let ok = success(&config.success, &alphas)?;
    println!(
        "episode {index}: cost {:.3}, final error {:.2}°, success {}, alphas {:?}",
        step_costs.iter().sum::<f64>(),
        ok.mean_abs_error_deg,
        ok.success,
        alphas.iter().map(|a| a.round()).collect::<Vec<_>>()
    );
    Ok(RolloutMsg {
        episode: u64::from(index),
        policy_version: policy.version,
        states,
        actions_applied: actions,
        late_steps: 0,
        cost: step_costs.iter().sum(),
        step_costs,
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .unwrap_or_else(|| "experiments/valve.toml".into());
    let mut exp = Experiment::load(std::path::Path::new(&path))?;
    if let Some(seed) = args.next() {
        exp.seed = seed.parse()?;
    }
    let config = LearnConfig::from_experiment(&exp)?;
    let mut data = Dataset::new(exp.state_dim(), exp.action_dim());
    let random = PolicyMsg {
        version: 0,
        controller: ControllerParams::Random {
            bounds: ActionBounds::symmetric(&exp.task.action_max),
        },
        u_max: exp.task.action_max.clone(),
    };
    let mut index = 0;
    for _ in 0..exp.protocol.random_episodes {
        data.add_rollout(&rollout(&exp, &random, EpisodeMode::Random, index)?)?;
        index += 1;
    }
    let mut previous = None;
    for iteration in 0..exp.protocol.learn_episodes {
        let t0 = Instant::now();
        let mut evals = 0;
        let imp = improve(
            &config,
            &data,
            previous.as_ref(),
            derive_seed(exp.seed, SeedUse::Train, u64::from(iteration)),
            derive_seed(exp.seed, SeedUse::Policy, u64::from(iteration)),
            &mut |p| {
                if let Progress::Optimising { evals: e, .. } = p {
                    evals = e;
                }
            },
        )?;
        println!(
            "iteration {iteration}: nlml {:.2}, J {:.3} -> {:.3} ({}, {} evals, {:.1} s); predicted alphas {:?}",
            imp.nlml,
            imp.initial_j,
            imp.predicted_j,
            imp.status,
            evals,
            t0.elapsed().as_secs_f64(),
            imp.predicted_means.iter().map(|m| m[0].round()).collect::<Vec<_>>()
        );
        let policy = PolicyMsg {
            version: u64::from(iteration) + 1,
            controller: imp.controller.to_params(),
            u_max: exp.task.action_max.clone(),
        };
        data.add_rollout(&rollout(&exp, &policy, EpisodeMode::Policy, index)?)?;
        previous = Some(imp.controller);
        index += 1;
    }
    Ok(())
}
