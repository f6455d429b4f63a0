//! A linear-mean GP recovers the linear trend of data that are linear plus a
//! small nonlinearity: y = A x + b + 0.05 sin(3 x_1) + N(0, 0.01²).

use faer::Mat;
use pilco::gp::train::{init_theta, train, TrainOptions};
use pilco::gp::MeanKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

#[test]
fn linear_mean_recovers_a_and_b() {
    let (n, d, e) = (100, 3, 2);
    let a_true = [[0.8, -0.5, 0.3], [-0.2, 1.1, 0.6]];
    let b_true = [0.5, -1.0];
    let mut rng = ChaCha8Rng::seed_from_u64(20240601);
    let x = Mat::from_fn(n, d, |_, _| rng.gen_range(-2.0..2.0));
    let y = Mat::from_fn(n, e, |i, o| {
        let lin: f64 = (0..d).map(|c| a_true[o][c] * x[(i, c)]).sum::<f64>() + b_true[o];
        let noise: f64 = rng.sample(StandardNormal);
        lin + 0.05 * (3.0 * x[(i, 0)]).sin() + 0.01 * noise
    });
    // The ridge least-squares start (what the mean would be without the GP).
    let ls: Vec<Vec<f64>> = (0..e)
        .map(|o| {
            let yo: Vec<f64> = (0..n).map(|i| y[(i, o)]).collect();
            init_theta(&x, &yo, MeanKind::Linear, o).unwrap()[d + 2..].to_vec()
        })
        .collect();
    let (model, report) = train(x, y, MeanKind::Linear, &TrainOptions::default()).unwrap();
    let mut worst = 0.0f64;
    for o in 0..e {
        let h = &model.hypers()[o];
        let r = &report.outputs[o];
        eprintln!(
            "output {o}: a = {:?} (true {:?}), b = {:.5} (true {}), ℓ = {:?}, σ_f = {:.4}, σ_n = {:.5}; \
             nlml {:.4}, {} line searches, {}",
            h.mean_weights,
            a_true[o],
            h.mean_bias,
            b_true[o],
            h.log_lengthscales.iter().map(|l| l.exp()).collect::<Vec<_>>(),
            h.log_signal_std.exp(),
            h.log_noise_std.exp(),
            r.nlml,
            r.iterations,
            r.status
        );
        eprintln!(
            "  least-squares start: a = {:?}, b = {:.5}",
            &ls[o][..d],
            ls[o][d]
        );
        // The sine lives on x_1. Least squares folds its linear part
        // (slope ≈ -0.0126, see below) into a_1; the GP should explain the
        // sine with its kernel and move a_1 toward the truth.
        let (gp_err, ls_err) = (
            (h.mean_weights[0] - a_true[o][0]).abs(),
            (ls[o][0] - a_true[o][0]).abs(),
        );
        assert!(
            gp_err < ls_err,
            "output {o}: a_1 error {gp_err} (GP) vs {ls_err} (least squares)"
        );
        for c in 0..d {
            worst = worst.max((h.mean_weights[c] - a_true[o][c]).abs());
        }
        worst = worst.max((h.mean_bias - b_true[o]).abs());
        // σ_n should find the injected noise level: 0.01 within a factor 2
        // (with n = 100 the ML estimate of a std has ~7% sampling error; the
        // factor leaves room for the GP absorbing part of the noise).
        let sn = h.log_noise_std.exp();
        assert!((0.005..0.02).contains(&sn), "output {o}: σ_n = {sn}");
    }
    eprintln!("largest |error| in a, b: {worst:.5}");
    // Tolerance 0.02. The nonlinearity 0.05 sin(3 x_1) has amplitude 0.05,
    // and its least-squares projection on x_1 over U[-2, 2] is a slope of
    // -0.0126 (E[x sin 3x] / E[x²]) and zero offset (it is odd), so even a
    // mean that absorbed all of its linear part is off by ~0.013; the noise
    // adds ~0.01/√(100·4/3) ≈ 0.001 per coefficient. b trades off against a
    // constant the kernel can absorb (σ_f ≈ 0.05 here, so up to ~0.01). A
    // mean stuck at zero or absorbed by the kernel (errors 0.2-1) fails by
    // far. Measured: 0.0073 (b of output 0); least squares alone: 0.012.
    assert!(worst <= 0.02, "largest error {worst}");
}
