//! The Robotino experiment files agree with the simulator: their plant table
//! is a valid `RobotinoConfig`, and the task and cost sections are the
//! simulator's bounds, start state, tracking noise, goal and wide cost.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use sim_robotino::{Robotino, RobotinoConfig, TargetId, TaskCost};
use std::path::Path;

fn floats(table: &toml::Table, section: &str, key: &str) -> Vec<f64> {
    table[section][key]
        .as_array()
        .unwrap_or_else(|| panic!("{section}.{key} is not an array"))
        .iter()
        .map(|v| v.as_float().unwrap())
        .collect()
}

fn check(file: &str, target: TargetId) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../experiments")
        .join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let exp: toml::Table = toml::from_str(&text).unwrap();
    assert_eq!(exp["plant"]["kind"].as_str(), Some("robotino"), "{file}");
    let config: RobotinoConfig = exp["plant"]["robotino"].clone().try_into().unwrap();
    config.validate().unwrap();
    assert_eq!(config.cost.target, target, "{file}");
    assert_eq!(
        config.cost,
        sim_robotino::CostConfig {
            target,
            ..Default::default()
        },
        "{file}: the plant's cost is the specification's"
    );

    let robot = Robotino::new(config.clone(), 0).unwrap();
    let action_max: Vec<f64> = robot.action_bounds().iter().map(|b| b.1).collect();
    assert_eq!(floats(&exp, "task", "action_max"), action_max, "{file}");
    let s0 = robot.true_observation().unwrap();
    let start = floats(&exp, "task", "start_mean");
    for (k, (a, b)) in start.iter().zip(&s0).enumerate() {
        assert!(
            (a - b).abs() < 1e-3,
            "{file}: start_mean[{k}] {a} vs s0 {b}"
        );
    }
    assert_eq!(
        floats(&exp, "task", "start_std"),
        config.tracking.std_devs().to_vec(),
        "{file}"
    );

    let cost = TaskCost::new(&config);
    assert_eq!(floats(&exp, "cost", "target"), cost.goal_state().to_vec());
    let weights = floats(&exp, "cost", "weights");
    for (k, (a, b)) in weights.iter().zip(cost.wide_weights()).enumerate() {
        assert!(
            (a - b).abs() < 1e-12,
            "{file}: cost.weights[{k}] {a} vs {b}"
        );
    }
    assert_eq!(exp["protocol"]["horizon"].as_integer(), Some(20));
}

#[test]
fn mug_experiment_matches_the_simulator() {
    check("robotino-mug.toml", TargetId::Mug);
}

#[test]
fn can_experiment_matches_the_simulator() {
    check("robotino-can.toml", TargetId::WateringCan);
}
