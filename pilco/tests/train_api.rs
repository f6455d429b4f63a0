//! Behaviour of `gp::train` beyond the numbers: errors, the noise floor,
//! seeded restarts, the report.

use faer::Mat;
use pilco::gp::train::{
    hyper_from_theta, init_theta, nlml_and_grad, sample_std, theta_from_hyper, theta_len, train,
    HypPenalty, TrainOptions,
};
use pilco::gp::{GpError, MeanKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn data(n: usize, d: usize, e: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Mat<f64> = Mat::from_fn(n, d, |_, _| rng.gen_range(-2.0..2.0));
    let y = Mat::from_fn(n, e, |i, o| {
        (x[(i, o % d)] * 1.3).sin() + 0.4 * x[(i, (o + 1) % d)] + 0.02 * rng.gen_range(-1.0..1.0)
    });
    (x, y)
}

#[test]
fn invalid_inputs_are_typed_errors() {
    let (x, y) = data(20, 2, 3, 1);
    let opts = TrainOptions::default();
    assert!(matches!(
        train(x.clone(), y.clone(), MeanKind::Identity, &opts),
        Err(GpError::IdentityNeedsStateInputs { e: 3, d: 2 })
    ));
    let (x1, y1) = data(1, 2, 1, 1);
    assert!(matches!(
        train(x1, y1, MeanKind::Zero, &opts),
        Err(GpError::Dimension(_))
    ));
    let mut xn = x.clone();
    xn[(3, 1)] = f64::NAN;
    assert!(matches!(
        train(xn, y.clone(), MeanKind::Zero, &opts),
        Err(GpError::NonFinite(_))
    ));
    let odd = TrainOptions {
        penalty: Some(HypPenalty {
            power: 3,
            ..HypPenalty::default()
        }),
        ..TrainOptions::default()
    };
    assert!(matches!(
        train(x.clone(), y.clone(), MeanKind::Zero, &odd),
        Err(GpError::InvalidOptions(_))
    ));
    let no_budget = TrainOptions {
        max_evals: 0,
        ..TrainOptions::default()
    };
    assert!(matches!(
        train(x.clone(), y.clone(), MeanKind::Zero, &no_budget),
        Err(GpError::InvalidOptions(_))
    ));
    let mut g = vec![0.0; 3];
    assert!(matches!(
        nlml_and_grad(&x, &[0.0; 20], MeanKind::Zero, 0, &[0.0; 4], None, &mut g),
        Err(GpError::Dimension(_))
    ));
}

#[test]
fn theta_layout_round_trips() {
    let (x, y) = data(15, 3, 1, 2);
    let yo: Vec<f64> = (0..15).map(|i| y[(i, 0)]).collect();
    for mean in [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear] {
        let t = init_theta(&x, &yo, mean, 0).unwrap();
        assert_eq!(t.len(), theta_len(mean, 3));
        let h = hyper_from_theta(&t, mean, 0, 3).unwrap();
        assert!(matches!(
            hyper_from_theta(&t[1..], mean, 0, 3),
            Err(GpError::Dimension(_))
        ));
        assert_eq!(theta_from_hyper(&h, mean), t);
        let (a, b) = pilco::gp::fixed_mean_params(mean, 0, 3);
        if mean != MeanKind::Linear {
            assert_eq!((h.mean_weights, h.mean_bias), (a, b));
        }
    }
}

#[test]
fn report_matches_the_model() {
    let (x, y) = data(40, 3, 2, 3);
    for mean in [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear] {
        let (model, report) = train(x.clone(), y.clone(), mean, &TrainOptions::default()).unwrap();
        assert_eq!(report.outputs.len(), 2);
        for (o, r) in report.outputs.iter().enumerate() {
            let t = theta_from_hyper(&model.hypers()[o], mean);
            let yo: Vec<f64> = (0..40).map(|i| y[(i, o)]).collect();
            let mut g = vec![0.0; t.len()];
            let v =
                nlml_and_grad(&x, &yo, mean, o, &t, Some(&HypPenalty::default()), &mut g).unwrap();
            // Same function at the same θ: equal to the last bit.
            assert_eq!(v.nlml, r.nlml);
            assert_eq!(v.penalty, r.penalty);
            let init = r.initial_objective.unwrap();
            assert!(
                r.objective < init,
                "{mean} output {o}: {} vs init {init}",
                r.objective
            );
            assert!(r.iterations <= 300 && r.evals <= 3000);
            // A well-conditioned problem: the optimum is a stationary point to
            // far better than the objective's size (~100).
            let gmax = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(
                gmax < 1e-3,
                "{mean} output {o}: ‖g‖∞ = {gmax} ({})",
                r.status
            );
        }
    }
}

#[test]
fn restarts_are_seeded_and_never_worse() {
    let (x, y) = data(30, 2, 1, 4);
    let base = train(
        x.clone(),
        y.clone(),
        MeanKind::Linear,
        &TrainOptions::default(),
    )
    .unwrap()
    .1;
    let opts = TrainOptions {
        restarts: 4,
        seed: 99,
        ..TrainOptions::default()
    };
    let (m1, r1) = train(x.clone(), y.clone(), MeanKind::Linear, &opts).unwrap();
    let (m2, r2) = train(x.clone(), y.clone(), MeanKind::Linear, &opts).unwrap();
    assert_eq!(m1.hypers(), m2.hypers(), "same seed, same result");
    assert_eq!(r1.outputs[0].starts, 5);
    assert_eq!(r1.outputs[0].best_start, r2.outputs[0].best_start);
    // Start 0 is the default start, so the best of five is at most it.
    assert!(r1.outputs[0].objective <= base.outputs[0].objective);
    assert!(r1.outputs[0].evals > base.outputs[0].evals);
}

#[test]
fn noise_floor_is_enforced_by_clamping() {
    // Noise-free data and no penalty: the likelihood keeps pushing σ_n down,
    // so training ends on the floor.
    let n = 25;
    let x = Mat::from_fn(n, 1, |i, _| -2.0 + 4.0 * i as f64 / (n - 1) as f64);
    let y = Mat::from_fn(n, 1, |i, _| (1.5 * x[(i, 0)]).sin());
    let rel = 1e-3;
    let opts = TrainOptions {
        penalty: None,
        noise_floor_rel: rel,
        ..TrainOptions::default()
    };
    let (model, _) = train(x, y.clone(), MeanKind::Zero, &opts).unwrap();
    let yo: Vec<f64> = (0..n).map(|i| y[(i, 0)]).collect();
    let floor = (sample_std(&yo).ln() + rel.ln()).exp();
    let sn = model.hypers()[0].log_noise_std.exp();
    eprintln!("σ_n = {sn:e}, floor {floor:e}");
    // Clamped exactly onto the floor (up to the exp/ln round trip).
    assert!(
        (sn - floor).abs() <= 1e-14 * floor,
        "σ_n = {sn}, floor {floor}"
    );
}
