//! The Robotino experiment files agree with the simulator: their plant table
//! is a valid `RobotinoConfig`, and the task and cost sections are the
//! simulator's bounds, start state, tracking noise, goal, wide and peaked
//! cost, wrapped angles and the random phase's horizon.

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
    assert_eq!(
        exp["plant"]["binary"].as_str(),
        Some("sim-robotino"),
        "{file}"
    );
    let mut settings = exp["plant"].as_table().unwrap().clone();
    settings.remove("binary");
    let config: RobotinoConfig = toml::Value::Table(settings).try_into().unwrap();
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
    // One row of weights per term: the wide one, then the peaked one.
    let rows = exp["cost"]["weights"]
        .as_array()
        .expect("cost.weights rows");
    assert_eq!(rows.len(), 2, "{file}: a wide and a peaked term");
    for (term, (row, expected)) in rows
        .iter()
        .zip([cost.wide_weights(), cost.peak_weights()])
        .enumerate()
    {
        let row: Vec<f64> = row
            .as_array()
            .expect("a row of weights")
            .iter()
            .map(|v| v.as_float().unwrap())
            .collect();
        for (k, (a, b)) in row.iter().zip(expected).enumerate() {
            assert!(
                (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                "{file}: cost.weights[{term}][{k}] {a} vs {b}"
            );
        }
    }
    let wrapped: Vec<i64> = exp["cost"]["wrap_angles"]
        .as_array()
        .expect("cost.wrap_angles")
        .iter()
        .map(|v| v.as_integer().unwrap())
        .collect();
    assert_eq!(wrapped, [6, 7, 8], "{file}: roll, pitch and yaw wrap");
    assert_eq!(exp["protocol"]["random_horizon"].as_integer(), Some(30));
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
