use super::STABLE_COV_OFF;
use crate::controller::rbf::{NOISE_STD, S_REGULARISER};
use crate::controller::{Controller, RbfController};
use faer::Mat;

/// Policy v3 of a valve run (seed 1), as logged: ten centres, β up to
/// 4e5 of both signs, length scales e^6.0 ≈ 400 and e^8.07 ≈ 3200
/// against centres spread over ≈ 50, so its kernel matrix is all but
/// rank one.
const CENTRES: [[f64; 2]; 10] = [
    [20.09315242756476, -9.151217914507514],
    [4.062305299396859, 19.219866519849532],
    [-7.653889337499564, -33.67498754079539],
    [-10.08327141995296, -25.351743227100375],
    [7.258808875627231, 18.427602772584613],
    [-0.4680961229379087, -32.2402958533449],
    [2.9381437280567813, 26.406331947728436],
    [7.543855736884383, 7.24337100292535],
    [18.55106940475055, 26.680559198036004],
    [12.303412610537368, 47.67653727021701],
];
const BETA: [f64; 10] = [
    -101438.4809602894,
    -67069.18046271971,
    89872.57113975169,
    10544.090321898475,
    -61707.970723357976,
    36631.741957361344,
    200953.9600960312,
    -360458.450083202,
    412254.35209507047,
    -159388.6205786344,
];
const LOG_LS: [f64; 2] = [5.999282478624195, 8.072368492094744];

fn degenerate_policy() -> RbfController {
    let ls = LOG_LS.map(f64::exp);
    let nc = CENTRES.len();
    // Targets y = (K + σ_n² I) β, so that the network's β is (up to the
    // solve's rounding) the logged one.
    let k = |i: usize, j: usize| {
        let q: f64 = (0..2)
            .map(|c| ((CENTRES[i][c] - CENTRES[j][c]) / ls[c]).powi(2))
            .sum();
        (-0.5 * q).exp() + if i == j { NOISE_STD * NOISE_STD } else { 0.0 }
    };
    let y: Vec<f64> = (0..nc)
        .map(|i| (0..nc).map(|j| k(i, j) * BETA[j]).sum())
        .collect();
    let mut p = vec![LOG_LS[0], LOG_LS[1], 0.0, NOISE_STD.ln()];
    for c in 0..2 {
        p.extend(CENTRES.iter().map(|x| x[c]));
    }
    p.extend(&y);
    RbfController::from_params(2, 1, nc, &p).unwrap()
}

/// `Var[π(x)]`, `x ~ N(mu, diag(sd²))`, by the trapezoid rule on
/// ±12 sd with steps of sd / 8 in each dimension, using the network's
/// own β. The integrand is analytic and Gaussian-weighted, for which the
/// rule's error falls like exp(-2π² / h²) (h = 1/8 in units of sd:
/// below 1e-300), and the cut at 12 sd leaves e^-72 of the mass; what
/// remains is evaluating π, whose terms (≤ 4e5) round to ≈ 1e-10 at
/// each node, which moves the variance by ≈ 1e-10 sd(π) at most. Two
/// passes (mean, then squared deviations).
fn quadrature_variance(rbf: &RbfController, mu: [f64; 2], sd: [f64; 2]) -> f64 {
    let beta = rbf.model().beta(0).unwrap().to_vec();
    let centres = rbf.centres();
    let ls = rbf.log_lengthscales();
    let ls = [ls[(0, 0)].exp(), ls[(0, 1)].exp()];
    let f = |x: [f64; 2]| -> f64 {
        (0..beta.len())
            .map(|i| {
                let q: f64 = (0..2)
                    .map(|c| ((x[c] - centres[(i, c)]) / ls[c]).powi(2))
                    .sum();
                beta[i] * (-0.5 * q).exp()
            })
            .sum()
    };
    let steps = 96_i32;
    let h = 12.0 / f64::from(steps);
    let mut nodes = Vec::new();
    for a in -steps..=steps {
        for b in -steps..=steps {
            let (ua, ub) = (f64::from(a) * h, f64::from(b) * h);
            let w = (-0.5 * (ua * ua + ub * ub)).exp();
            nodes.push((w, f([mu[0] + sd[0] * ua, mu[1] + sd[1] * ub])));
        }
    }
    let total: f64 = nodes.iter().map(|n| n.0).sum();
    let mean = nodes.iter().map(|n| n.0 * n.1).sum::<f64>() / total;
    nodes
        .iter()
        .map(|n| n.0 * (n.1 - mean).powi(2))
        .sum::<f64>()
        / total
}

/// The cancellation-free covariance against quadrature, and what it
/// replaced. Measured relative errors: 3.0e-10 to 7.1e-9 (at the
/// tightest inputs that is ≈ 5e-12 absolute, the quadrature's own
/// level), against 2e-6 to 0.10 for `Σ Ω - m²` as it comes, whose
/// rounding (≈ ε |β|₁² ≈ 5e-4) is of the size of the variance itself
/// where the input is tight. The bound, 1e-7, leaves a margin of 14.
#[test]
fn a_degenerate_rbf_policy_keeps_its_variance() {
    let rbf = degenerate_policy();
    for (mu, sd, plain_off) in [
        ([90.0, 0.0], [0.2, 1.0], true),
        ([90.0, 0.0], [2.0, 10.0], false),
        ([60.0, 20.0], [5.0, 30.0], false),
        ([10.0, 0.0], [0.2, 1.0], true),
    ] {
        let s = Mat::from_fn(2, 2, |i, j| if i == j { sd[i] * sd[i] } else { 0.0 });
        let truth = quadrature_variance(&rbf, mu, sd) + S_REGULARISER;
        let stable = rbf.moments(&mu, s.as_ref(), false).unwrap().cov[(0, 0)];
        STABLE_COV_OFF.with(|c| c.set(true));
        let plain = rbf.moments(&mu, s.as_ref(), false).unwrap().cov[(0, 0)];
        STABLE_COV_OFF.with(|c| c.set(false));
        let rel = |v: f64| ((v - truth) / truth).abs();
        assert!(
            rel(stable) < 1e-7,
            "mu {mu:?}, sd {sd:?}: {stable:e} vs {truth:e}"
        );
        // The test sees the difference: the plain form is far off here.
        if plain_off {
            assert!(
                rel(plain) > 1e-3,
                "mu {mu:?}, sd {sd:?}: plain {plain:e} vs {truth:e}"
            );
        }
    }
}
