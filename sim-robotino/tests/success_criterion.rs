//! `experiments/robotino-mug.toml` and `robotino-can.toml` declare the
//! Robotino's success criterion in `[task.success]`, which `lab` evaluates
//! with `plant_spec`; on rollouts of the real plant and on states around
//! the goal it gives exactly (bit for bit) what `lab` computed before (the
//! final TCP position within 5 cm of the goal's, scored in cm), kept here
//! as the oracle. And the plant's `plot` draws what `lab` drew before.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::Plant;
use plant_spec::{PlantView, PlotRollout};
use rand::{Rng, SeedableRng};
use sim_robotino::{RobotinoConfig, RobotinoPlant, STATE_DIM};
use std::path::Path;

fn experiment(name: &str) -> PlantView {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../experiments")
        .join(format!("{name}.toml"));
    let view = PlantView::from_toml_str(&std::fs::read_to_string(path).unwrap(), name).unwrap();
    view.validate(bus::messages::MAX_HORIZON).unwrap();
    view
}

/// `lab`'s old `PlantConfig::success` for the Robotino, verbatim.
fn old(c: &RobotinoConfig, states: &[Vec<f64>]) -> Option<(bool, f64)> {
    let last = states.last()?;
    if last.len() != STATE_DIM {
        return None;
    }
    let goal = c.goal().tcp_pose;
    let d = (0..3)
        .map(|k| (last[3 + k] - goal[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    d.is_finite().then_some((d <= 0.05, 100.0 * d))
}

fn rollout(plant: &mut RobotinoPlant, seed: u64, horizon: u32) -> Vec<Vec<f64>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let bounds = plant.action_bounds();
    let mut states = vec![plant.reset(seed).unwrap()];
    for _ in 0..horizon {
        let u: Vec<f64> = bounds
            .lower
            .iter()
            .zip(&bounds.upper)
            .map(|(&l, &h)| rng.gen_range(l..h))
            .collect();
        states.push(plant.step(&u).unwrap().observation);
    }
    states
}

#[test]
fn the_declared_criterion_scores_robotino_rollouts_as_lab_did() {
    for name in ["robotino-mug", "robotino-can"] {
        let view = experiment(name);
        let spec = view.task.success.clone().expect("[task.success]");
        let config = sim_robotino::resolve(&view).unwrap();
        let goal = config.goal().tcp_pose;
        let mut cases: Vec<Vec<Vec<f64>>> = Vec::new();
        let mut plant = RobotinoPlant::new(config.clone(), 0).unwrap();
        for seed in 0..6 {
            cases.push(rollout(&mut plant, seed, view.protocol.horizon));
        }
        // Final states around the goal: on it, inside, near and on the
        // 5 cm sphere along each axis and diagonally, outside.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for r in [0.0, 0.01, 0.0499, 0.05, 0.0500001, 0.08] {
            for dir in [
                [1.0, 0.0, 0.0],
                [0.0, -1.0, 0.0],
                [0.0, 0.0, 1.0],
                [0.6, 0.0, 0.8],
            ] {
                let mut last = view.task.start_mean.clone();
                for k in 0..3 {
                    last[3 + k] = goal[k] + r * dir[k];
                }
                last[6] = rng.gen_range(-3.0..3.0);
                cases.push(vec![view.task.start_mean.clone(), last]);
            }
        }
        let (mut hits, mut misses) = (0, 0);
        for (i, states) in cases.iter().enumerate() {
            let new = spec.evaluate(states).map(|o| (o.success, o.score)).unwrap();
            let expected = old(&config, states).unwrap();
            assert_eq!(new.0, expected.0, "{name} case {i}");
            assert_eq!(
                new.1.to_bits(),
                expected.1.to_bits(),
                "{name} case {i}: {} vs {}",
                new.1,
                expected.1
            );
            if expected.0 {
                hits += 1;
            } else {
                misses += 1;
            }
        }
        assert!(hits > 0 && misses > 0, "{name}: {hits} / {misses}");
        let mut bad = cases[0].clone();
        bad.last_mut().unwrap()[4] = f64::INFINITY;
        assert_eq!(spec.evaluate(&bad), None);
        assert_eq!(old(&config, &bad), None);
        assert_eq!(spec.unit_suffix(), " cm");
    }
}

#[test]
fn plot_draws_every_rollouts_paths_as_lab_did() {
    let dir = tempfile::tempdir().unwrap();
    // A straight TCP path from s₀ towards the mug, the base following.
    let states: Vec<Vec<f64>> = (0..=20)
        .map(|t| {
            let a = f64::from(t) / 20.0;
            vec![
                0.3 * a,
                0.2 * a,
                0.4 * a,
                0.421 + 0.2 * a,
                0.4 * a,
                0.149 - 0.07 * a,
                0.0,
                0.5 * a,
                0.5 * a,
            ]
        })
        .collect();
    let rollouts = vec![
        PlotRollout {
            states: states.clone(),
        },
        PlotRollout { states },
    ];
    let out = dir.path().join("paths");
    let plots =
        sim_robotino::plot_rollouts(&RobotinoConfig::default(), &rollouts, &out, 3).unwrap();
    assert_eq!(plots.len(), 2);
    for (k, p) in plots.iter().enumerate() {
        for f in [&p.svg, &p.png] {
            assert!(f.starts_with(&out), "{}", f.display());
            assert!(
                std::fs::metadata(f).unwrap().len() > 1000,
                "{}",
                f.display()
            );
        }
        assert!(p.svg.ends_with(format!("episode-{}.svg", 3 + k)));
    }
    let short = [PlotRollout {
        states: vec![vec![0.0; 8]],
    }];
    let err = sim_robotino::plot_rollouts(&RobotinoConfig::default(), &short, &out, 0).unwrap_err();
    assert!(err.to_string().contains("8 entries"), "{err}");
}
