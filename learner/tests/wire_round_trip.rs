//! The policy the learner publishes is the policy the runner executes: a
//! learned controller, turned into wire parameters (`to_params`) and rebuilt
//! by `policy-runner` (`policy_wire::Controller::from_policy`, which keeps
//! the RBF weights as published), gives the same actions, bit for bit.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions

use bus::{EpisodeMode, PolicyMsg};
use faer::Mat;
use learner::Controller;
use pilco::controller::{LinearController, RbfController, Squashed};
use policy_runner::policy::EpisodePolicy;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn check(controller: &Controller, states: &[[f64; 2]], tol: f64) {
    let msg = PolicyMsg {
        version: 3,
        controller: controller.to_params(),
        u_max: vec![20.0],
    };
    let runner = EpisodePolicy::new(&msg, EpisodeMode::Policy, 0).unwrap();
    for x in states {
        let want = controller.action(x).unwrap();
        let got = runner.action(0, x).unwrap();
        assert!(
            (want[0] - got[0]).abs() <= tol,
            "at {x:?}: learner {want:?}, runner {got:?}"
        );
    }
}

#[test]
fn rbf_and_linear_policies_survive_the_wire() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let nc = 10;
    let centres = Mat::from_fn(nc, 2, |_, j| {
        if j == 0 {
            rng.gen_range(0.0..100.0)
        } else {
            rng.gen_range(-100.0..100.0)
        }
    });
    let targets = Mat::from_fn(nc, 1, |_, _| rng.gen_range(-1.5..1.5));
    let log_ls = Mat::from_fn(1, 2, |_, j| if j == 0 { 20f64.ln() } else { 60f64.ln() });
    let rbf = RbfController::new(centres, targets, log_ls).unwrap();
    let rbf = Controller::Rbf(Squashed::new(rbf, vec![20.0]).unwrap());
    let states: Vec<[f64; 2]> = (0..50)
        .map(|_| [rng.gen_range(0.0..100.0), rng.gen_range(-150.0..150.0)])
        .collect();
    // The same weights through the same evaluation: no round-off at all.
    check(&rbf, &states, 0.0);

    let lin =
        LinearController::new(Mat::from_fn(1, 2, |_, j| [0.02, -0.01][j]), vec![-0.5]).unwrap();
    let lin = Controller::Linear(Squashed::new(lin, vec![20.0]).unwrap());
    check(&lin, &states, 0.0);
}
