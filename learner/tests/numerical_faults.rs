//! A learning iteration whose training fails keeps the last good policy
//! and says so (issue 18, numerical faults).
//!
//! The valve experiment (small budgets) is driven through the protocol
//! engine with rollouts of a damped linear plant. Iteration 0 learns a
//! policy. The rollout of its episode then carries a state of 1e300: finite
//! (it passes the bus's validation and the dataset's checks) but its
//! square overflows, so training the dynamics GP fails for real (the
//! Cholesky factorisation of the linear mean's ridge Gram matrix fails at
//! every jitter). The protocol must keep policy 1,
//! republish its controller as version 2, report the failure, and record
//! "failed, previous policy kept" in the iteration's status.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use bus::RolloutMsg;
use learner::experiment::Experiment;
use learner::improve::ImproveError;
use learner::protocol::{EpisodePlan, Prepared, Protocol, Step};

fn small_valve() -> Experiment {
    let text = include_str!("../../experiments/valve.toml");
    let mut exp = Experiment::from_toml_str(text, "valve.toml").unwrap();
    exp.protocol.random_episodes = 1;
    exp.protocol.learn_episodes = 2;
    exp.protocol.horizon = 8;
    exp.protocol.random_horizon = None;
    exp.policy.centres = 4;
    exp.policy.max_line_searches = 4;
    exp.policy.max_evals = 40;
    exp.model.train_line_searches = 30;
    exp.validate().unwrap();
    exp
}

/// A rollout answering `plan` from a damped linear plant; `blow_up` puts
/// a state of 1e300 at step 3.
fn rollout(plan: &EpisodePlan, blow_up: bool) -> RolloutMsg {
    let h = plan.horizon as usize;
    let mut x = vec![10.0 + plan.index as f64, 0.0];
    let (mut states, mut actions) = (vec![x.clone()], Vec::new());
    for t in 0..h {
        let u = 5.0 * ((t as f64) + plan.index as f64).sin();
        x = vec![x[0] + 0.2 * x[1], 0.8 * x[1] + 0.5 * u];
        if blow_up && t == 3 {
            x[0] = 1e300;
        }
        states.push(x.clone());
        actions.push(vec![u]);
    }
    RolloutMsg {
        episode: u64::from(plan.index),
        policy_version: plan.policy_version,
        states,
        actions_applied: actions,
        late_steps: 0,
        step_costs: vec![0.5; h + 1],
        cost: 0.5 * (h + 1) as f64,
    }
}

#[test]
fn failed_training_keeps_the_last_good_policy_and_reports_it() {
    let exp = small_valve();
    let mut protocol = Protocol::new(&exp, Prepared::fresh(&exp)).unwrap();
    let mut failures = Vec::new();
    loop {
        match protocol.next_step() {
            Step::Episode(plan) => {
                // Episode 1 runs policy 1, the first learned one.
                let blow_up = plan.policy_version == 1;
                let r = rollout(&plan, blow_up);
                protocol.check(&r).unwrap();
                protocol.record(&plan, r).unwrap();
            }
            Step::Learn(iteration) => {
                let result = iteration.run(&mut |_| {});
                let done = protocol.complete(&iteration, result).unwrap();
                failures.push((
                    done.policy.version,
                    done.failure.as_ref().map(ToString::to_string),
                    done.improvement.status.clone(),
                    matches!(done.failure, Some(ImproveError::Train { .. })),
                ));
            }
            Step::Done => break,
        }
    }
    eprintln!("{failures:#?}");
    assert_eq!(failures.len(), 2);
    let (v1, f1, _, _) = &failures[0];
    assert_eq!((*v1, f1), (1, &None), "iteration 0 learns");
    let (v2, f2, status2, is_train) = &failures[1];
    assert_eq!(*v2, 2);
    assert!(*is_train, "iteration 1 fails in training: {f2:?}");
    assert!(
        status2.starts_with("failed, previous policy kept: training the dynamics model"),
        "{status2}"
    );
    let p1 = protocol.policy(1).unwrap();
    let p2 = protocol.policy(2).unwrap();
    assert_eq!(p2.controller, p1.controller, "policy 2 is policy 1 again");
    assert_eq!(p2.u_max, p1.u_max);
}
