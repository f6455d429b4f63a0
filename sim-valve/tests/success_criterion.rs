//! `experiments/valve.toml` declares the valve's success criterion in
//! `[task.success]`, which `lab` evaluates with `plant_spec`; on rollouts
//! of the real plant it gives exactly (bit for bit) what the valve's own
//! [`sim_valve::success`] gives (what `lab` scored the valve with before),
//! and the resolved valve takes its own criterion from it.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::Plant;
use plant_spec::PlantView;
use rand::{Rng, SeedableRng};
use sim_valve::{SuccessConfig, ValvePlant};
use std::path::Path;

fn valve_experiment() -> PlantView {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/valve.toml");
    let view =
        PlantView::from_toml_str(&std::fs::read_to_string(path).unwrap(), "valve.toml").unwrap();
    view.validate(bus::messages::MAX_HORIZON).unwrap();
    view
}

/// One episode: random voltages, or a proportional controller around the
/// hold voltage that reaches 90° with a gain of `gain` V/°.
fn rollout(plant: &mut ValvePlant, seed: u64, gain: Option<f64>, horizon: usize) -> Vec<Vec<f64>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut states = vec![plant.reset(seed).unwrap()];
    for _ in 0..horizon {
        let x = states.last().unwrap().clone();
        let u = match gain {
            None => rng.gen_range(-20.0..20.0),
            Some(k) => (9.2 + k * (90.0 - x[0])).clamp(-20.0, 20.0),
        };
        states.push(plant.step(&[u]).unwrap().observation);
    }
    states
}

/// The old scoring, as `lab` did it (`PlantConfig::success` for the valve).
fn old(config: &SuccessConfig, states: &[Vec<f64>]) -> Option<(bool, f64)> {
    let alphas: Vec<f64> = states.iter().filter_map(|x| x.first().copied()).collect();
    sim_valve::success(config, &alphas)
        .ok()
        .map(|r| (r.success, r.mean_abs_error_deg))
}

#[test]
fn the_declared_criterion_scores_valve_rollouts_as_the_valve_does() {
    let view = valve_experiment();
    let spec = view
        .task
        .success
        .clone()
        .expect("valve.toml has [task.success]");
    let config = sim_valve::resolve(&view).unwrap();
    // What `lab` used before: the resolved valve's own criterion (the
    // specification's, valve.toml set none).
    assert_eq!(config.success, SuccessConfig::default());
    let mut plant = ValvePlant::new(config.clone(), 0).unwrap();
    let (mut hits, mut misses) = (0, 0);
    for seed in 0..40u64 {
        let gain = match seed % 4 {
            0 => None,
            1 => Some(0.5),
            2 => Some(2.0),
            _ => Some(0.05),
        };
        let states = rollout(&mut plant, seed, gain, config.horizon_steps);
        let new = spec.evaluate(&states).map(|o| (o.success, o.score));
        let expected = old(&config.success, &states);
        assert!(expected.is_some(), "seed {seed}");
        let (n, e) = (new.unwrap(), expected.unwrap());
        assert_eq!(n.0, e.0, "seed {seed}");
        assert_eq!(
            n.1.to_bits(),
            e.1.to_bits(),
            "seed {seed}: {} vs {}",
            n.1,
            e.1
        );
        if e.0 {
            hits += 1;
        } else {
            misses += 1;
        }
        // Too short, or not finite: neither scores it.
        assert_eq!(spec.evaluate(&states[..4]), None);
        assert_eq!(old(&config.success, &states[..4]), None);
        let mut bad = states.clone();
        bad[14][0] = f64::NAN;
        assert_eq!(spec.evaluate(&bad), None);
        assert_eq!(old(&config.success, &bad), None);
    }
    assert!(
        hits > 0 && misses > 0,
        "{hits} successes, {misses} failures"
    );
    assert_eq!(spec.unit_suffix(), "°");
}
