//! Every driver of the protocol engine (`learner::protocol`) gives the same
//! run: the learner node over Zenoh with the real plant and runner
//! processes (what `lab run` records), lab's monitor (its summary.json),
//! offline re-learning from the log, and the in-process driver
//! (`lab::inprocess`, what `lab/examples/offline_run.rs` runs) with the
//! valve plant stepped in-line. Same episode requests, same rollouts, same
//! policies, bit for bit.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use e2e_tests::{
    assert_success, finish, free_port, lab_run, read_json, run_dir, temp_dir, unique_run,
    valve_experiment, RUN_WAIT,
};
use lab::resolve::{resolve, Overrides, PlantResolution, ResolveError};
use learner::offline::{read_run, relearn, same_bits};
use learner::protocol::{Prepared, Schedule};

#[tokio::test(flavor = "multi_thread")]
async fn every_driver_of_the_protocol_gives_the_same_run() {
    let tmp = temp_dir();
    // 1 random + 3 learned episodes: three learning iterations, each warm
    // started from the one before.
    let experiment = valve_experiment(tmp.path(), "drivers", &[("learn_episodes", "3")]);
    let out = temp_dir();
    let child = lab_run(&experiment, out.path(), &unique_run("drivers"), free_port())
        .spawn()
        .expect("spawn lab");
    let done = finish(child, "lab run", RUN_WAIT).await;
    assert_success(&done, "lab run");
    let dir = run_dir(out.path());

    // The node, as the log has it.
    let logged = read_run(&dir.join("log.mcap"), false).unwrap();
    let exp = logged.experiment().unwrap();
    assert_eq!(logged.episodes.len(), 4);
    assert_eq!(logged.policies.len(), 4);
    let schedule = Schedule::new(&exp);
    for e in &logged.episodes {
        let plan = schedule.plan(e.index).unwrap();
        assert!(plan.is(&e.request), "episode {}: {:?}", e.index, e.request);
        assert_eq!(e.request.episode, u64::from(e.index));
    }

    // The in-process driver: same requests, rollouts and policies.
    // The valve resolved by its own crate, as `sim-valve resolve` does for lab.
    let valve_resolver = |e: &learner::Experiment| -> Result<PlantResolution, ResolveError> {
        Ok((sim_valve::resolve_output(&e.plant_view())?, None))
    };
    let resolved = resolve(&experiment, &Overrides::default(), &valve_resolver).unwrap();
    let valve = sim_valve::resolve::config_from_settings(resolved.plant.settings()).unwrap();
    let mut plant = sim_valve::plant::ValvePlant::new(valve, 0).unwrap();
    let cost = plant.cost_fn();
    let mut plans = Vec::new();
    let (outcome, data) = lab::inprocess::run(
        &exp,
        &mut plant,
        &cost,
        Prepared::fresh(&exp),
        &mut |event| {
            if let lab::inprocess::Event::Episode { plan, .. } = event {
                plans.push(*plan);
            }
        },
    )
    .unwrap();
    assert_eq!(data.len(), 60);
    assert_eq!(plans.len(), logged.episodes.len());
    for (plan, e) in plans.iter().zip(&logged.episodes) {
        assert!(plan.is(&e.request), "in-process episode {}", plan.index);
    }
    for (mine, theirs) in outcome.episodes.iter().zip(&logged.episodes) {
        assert_eq!(
            mine.rollout, theirs.rollout,
            "rollout of episode {}",
            mine.index
        );
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&mine.rollout.step_costs),
            bits(&theirs.rollout.step_costs)
        );
    }
    assert_eq!(outcome.policies.len(), logged.policies.len());
    for (mine, theirs) in outcome.policies.iter().zip(&logged.policies) {
        assert!(
            same_bits(mine, theirs),
            "in-process policy v{} differs from the node's",
            mine.version
        );
    }

    // Offline re-learning from the log.
    let again = relearn(&logged, &exp, None, &mut |_, _| {}).unwrap();
    assert_eq!(again.len(), 3);
    for r in &again {
        assert_eq!(
            r.identical(),
            Some(true),
            "re-learned v{}",
            r.policy.version
        );
    }

    // Lab's monitor: its summary and policies are the node's.
    let summary = read_json(&dir.join("summary.json"));
    let episodes = summary["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), logged.episodes.len());
    for (s, e) in episodes.iter().zip(&logged.episodes) {
        assert_eq!(s["index"].as_u64(), Some(u64::from(e.index)));
        assert_eq!(s["policy_version"].as_u64(), Some(e.request.policy_version));
        assert_eq!(s["wire_episode"].as_u64(), Some(e.request.episode));
        assert_eq!(
            s["cost"].as_f64().map(f64::to_bits),
            Some(e.rollout.cost.to_bits())
        );
    }
    let lab_policies: Vec<bus::PolicyMsg> =
        serde_json::from_value(read_json(&dir.join("policies.json"))).unwrap();
    assert_eq!(lab_policies.len(), logged.policies.len());
    for (a, b) in lab_policies.iter().zip(&logged.policies) {
        assert!(same_bits(a, b), "lab's policy v{}", a.version);
    }
}
