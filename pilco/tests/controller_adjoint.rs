//! The controllers' reverse mode ([`Controller::vjp`]) against their
//! forward Jacobians ([`Controller::moments`] with derivatives, themselves
//! checked against finite differences in `controller_derivatives.rs`), at
//! random Gaussian states with random adjoints `(M̄, S̄, C̄)`: the RBF
//! network, the linear controller, both squashed, at small and Robotino
//! (9 states, 9 actions) shapes; and the mean-only GP's parameter adjoint
//! against its parameter Jacobians.
//!
//! Both sides are analytic and sum the same terms in another order, so
//! they agree to rounding relative to the size of the terms:
//! `max |vjp - Jᵀ v| ≤ 1e-10 · max |Jᵀ v|` (the RBF's `S` subtracts sums of
//! `β_i β_j Q_ij` with `|β| ≤ 30`, so its derivatives carry ~1e3 ε of
//! cancellation relative to their size; 1e-10 leaves a factor ~500 of
//! room, and a wrong or missing term gives O(1) relative errors).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{normal, random_spd};
use faer::Mat;
use pilco::controller::{Controller, ControllerTape, LinearController, RbfController, Squashed};
use pilco::gp::param_derivs::{MeanOnlyGp, MeanOnlyGradient};
use pilco::linalg::vec_index;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-10;

fn random_rbf(rng: &mut ChaCha8Rng, d: usize, f: usize, nc: usize) -> RbfController {
    for _ in 0..10_000 {
        let centres = Mat::from_fn(nc, d, |_, _| normal(rng));
        let targets = Mat::from_fn(nc, f, |_, _| 0.5 * normal(rng));
        let log_ls = Mat::from_fn(f, d, |_, _| {
            rng.gen_range(-0.4..0.4) + 0.3 * (d as f64).ln()
        });
        let con = RbfController::new(centres, targets, log_ls).unwrap();
        let max_beta = (0..f)
            .flat_map(|a| con.model().beta(a).unwrap().iter().map(|b| b.abs()))
            .fold(0.0, f64::max);
        if max_beta <= 30.0 {
            return con;
        }
    }
    panic!("no well-conditioned RBF network with nc = {nc}, D = {d}, F = {f}");
}

fn random_linear(rng: &mut ChaCha8Rng, d: usize, f: usize) -> LinearController {
    let w = Mat::from_fn(f, d, |_, _| 0.7 * normal(rng));
    let b: Vec<f64> = (0..f).map(|_| 0.5 * normal(rng)).collect();
    LinearController::new(w, b).unwrap()
}

fn max_abs(v: impl Iterator<Item = f64>) -> f64 {
    v.fold(0.0, |a, x| a.max(x.abs()))
}

fn mat_entries(m: &Mat<f64>) -> Vec<f64> {
    (0..m.nrows() * m.ncols())
        .map(|k| m[(k % m.nrows(), k / m.nrows())])
        .collect()
}

fn close(what: &str, a: &[f64], b: &[f64]) -> Result<(), TestCaseError> {
    close_at(what, a, b, max_abs(b.iter().copied()))
}

fn close_at(what: &str, a: &[f64], b: &[f64], scale: f64) -> Result<(), TestCaseError> {
    prop_assert_eq!(a.len(), b.len());
    let err = max_abs(a.iter().zip(b).map(|(x, y)| x - y));
    prop_assert!(
        err <= TOL * scale.max(1e-12),
        "{what}: reverse vs forward differ by {err:e} (scale {scale:e})"
    );
    Ok(())
}

fn check(what: &str, con: &dyn Controller, seed: u64) -> Result<(), TestCaseError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let (d, f, p) = (con.state_dim(), con.action_dim(), con.num_params());
    let m: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
    let s = random_spd(&mut rng, d, 0.2, 0.02);
    let m_bar: Vec<f64> = (0..f).map(|_| normal(&mut rng)).collect();
    let s_bar = Mat::from_fn(f, f, |_, _| normal(&mut rng));
    let c_bar = Mat::from_fn(d, f, |_, _| normal(&mut rng));

    let fwd = con.moments(&m, s.as_ref(), true).unwrap();
    let (adj, tape) = con.moments_for_adjoint(&m, s.as_ref()).unwrap();
    // The same forward values.
    close(&format!("{what} M"), &adj.mean, &fwd.mean)?;
    close(
        &format!("{what} S"),
        &mat_entries(&adj.cov),
        &mat_entries(&fwd.cov),
    )?;
    close(
        &format!("{what} C"),
        &mat_entries(&adj.c),
        &mat_entries(&fwd.c),
    )?;

    let oracle = ControllerTape::from_jacobians(fwd.derivs.unwrap());
    let mut g_ref = vec![0.0; p];
    let (mu_ref, sig_ref) = oracle
        .jacobian_vjp(&m_bar, s_bar.as_ref(), c_bar.as_ref(), &mut g_ref)
        .unwrap();
    let mut g = vec![0.0; p];
    let (mu, sig) = con
        .vjp(&tape, &m_bar, s_bar.as_ref(), c_bar.as_ref(), &mut g)
        .unwrap();
    close(&format!("{what} m̄"), &mu, &mu_ref)?;
    close(
        &format!("{what} s̄"),
        &mat_entries(&sig),
        &mat_entries(&sig_ref),
    )?;
    close(&format!("{what} p̄"), &g, &g_ref)?;
    // A tape of another controller is an error, not a wrong answer.
    let other = random_linear(&mut rng, d, f);
    let (_, other_tape) = other.moments_for_adjoint(&m, s.as_ref()).unwrap();
    if !what.starts_with("linear") {
        prop_assert!(con
            .vjp(&other_tape, &m_bar, s_bar.as_ref(), c_bar.as_ref(), &mut g)
            .is_err());
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn controller_vjp_matches_forward_jacobians(
        seed in any::<u64>(),
        d in 1usize..=4,
        f in 1usize..=3,
        nc in 1usize..=12,
    ) {
        // Few centres in few dimensions, so that a well-conditioned network exists.
        let nc = nc.min(3 * d + 1);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let u_max: Vec<f64> = (0..f).map(|_| rng.gen_range(0.5..3.0)).collect();
        check("rbf", &random_rbf(&mut rng, d, f, nc), seed)?;
        check("linear", &random_linear(&mut rng, d, f), seed)?;
        check(
            "squashed rbf",
            &Squashed::new(random_rbf(&mut rng, d, f, nc), u_max.clone()).unwrap(),
            seed,
        )?;
        check(
            "squashed linear",
            &Squashed::new(random_linear(&mut rng, d, f), u_max).unwrap(),
            seed,
        )?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4, ..ProptestConfig::default() })]

    #[test]
    fn controller_vjp_matches_forward_jacobians_at_robotino_shape(
        seed in any::<u64>(),
        nc in 5usize..=20,
    ) {
        let (d, f) = (9, 9);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let u_max: Vec<f64> = (0..f).map(|_| rng.gen_range(0.1..0.5)).collect();
        check("rbf", &random_rbf(&mut rng, d, f, nc), seed)?;
        check(
            "squashed rbf",
            &Squashed::new(random_rbf(&mut rng, d, f, nc), u_max.clone()).unwrap(),
            seed,
        )?;
        check(
            "squashed linear",
            &Squashed::new(random_linear(&mut rng, d, f), u_max).unwrap(),
            seed,
        )?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// The mean-only GP with free hyperparameters (signal and noise
    /// included): [`MeanOnlyGp::vjp`] against the transposed parameter
    /// Jacobians of [`MeanOnlyGp::moments`], and its `mu` adjoint against
    /// `-Σ_i ∂L/∂x_i` of the explicit part (the mean enters only through
    /// `x_i - mu`).
    #[test]
    fn mean_only_gp_vjp_matches_parameter_jacobians(
        seed in any::<u64>(),
        d in 1usize..=4,
        e in 1usize..=3,
        n in 2usize..=15,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Mat::from_fn(n, d, |_, _| normal(&mut rng));
        let y = Mat::from_fn(n, e, |_, _| 0.5 * normal(&mut rng));
        let hyp = Mat::from_fn(d + 2, e, |r, _| {
            if r < d {
                rng.gen_range(-0.2..0.5)
            } else if r == d {
                rng.gen_range(-0.5..0.5)
            } else {
                // σ_n ≥ e⁻², so cond(K + σ_n² I) ≲ n σ_f² / σ_n² ~ 1e3: the
                // two sides' rounding (through α = (K + σ_n² I)⁻¹ β̄) stays
                // well below the tolerance. With σ_n down to e⁻³ and 13
                // points on a line, 1.5e-10 relative was seen.
                rng.gen_range(-2.0..-1.0)
            }
        });
        let gp = MeanOnlyGp::new(x, y, hyp).unwrap();
        let m: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
        let s = random_spd(&mut rng, d, 0.2, 0.02);
        let m_bar: Vec<f64> = (0..e).map(|_| normal(&mut rng)).collect();
        let s_bar = Mat::from_fn(e, e, |_, _| normal(&mut rng));
        let v_bar = Mat::from_fn(d, e, |_, _| normal(&mut rng));

        let fwd = gp.moments(&m, s.as_ref(), true).unwrap();
        let pd = fwd.params.unwrap();
        let (_, cache) = gp.moments_with_cache(&m, s.as_ref()).unwrap();
        let mut g = MeanOnlyGradient::zeros(&gp);
        gp.vjp(&cache, &m_bar, s_bar.as_ref(), v_bar.as_ref(), &mut g).unwrap();
        // vᵀ J for each parameter block, v = [M̄; vec S̄; vec V̄].
        let contract = |dm: &Mat<f64>, ds: &Mat<f64>, dv: &Mat<f64>| -> Vec<f64> {
            (0..dm.ncols())
                .map(|q| {
                    let mut v = 0.0;
                    for a in 0..e {
                        v += dm[(a, q)] * m_bar[a];
                        for b in 0..e {
                            v += ds[(vec_index(a, b, e), q)] * s_bar[(a, b)];
                        }
                        for r in 0..d {
                            v += dv[(vec_index(r, a, d), q)] * v_bar[(r, a)];
                        }
                    }
                    v
                })
                .collect()
        };
        let rx = contract(&pd.dm_dinputs, &pd.ds_dinputs, &pd.dv_dinputs);
        let ry = contract(&pd.dm_dtargets, &pd.ds_dtargets, &pd.dv_dtargets);
        let rh = contract(&pd.dm_dhyp, &pd.ds_dhyp, &pd.dv_dhyp);
        // The hyperparameter entries are sums of terms of the size of the
        // whole gradient (through α = (K + σ_n² I)⁻¹ β̄, as the inputs' and
        // targets' entries) that can cancel to a much smaller total, so all
        // three blocks are compared at the scale of the largest entry.
        let scale = max_abs(rx.iter().chain(&ry).chain(&rh).copied());
        close_at("X̄", &mat_entries(&g.inputs), &rx, scale)?;
        close_at("Ȳ", &mat_entries(&g.targets), &ry, scale)?;
        close_at("hyp̄", &mat_entries(&g.hyp), &rh, scale)?;

        let pa = cache.param_vjp(&m_bar, s_bar.as_ref(), v_bar.as_ref()).unwrap();
        let (mu_bar, _) = cache.vjp(&m_bar, s_bar.as_ref(), v_bar.as_ref()).unwrap();
        let from_inputs: Vec<f64> = (0..d)
            .map(|c| -(0..n).map(|i| pa.inputs[(i, c)]).sum::<f64>())
            .collect();
        // A sum of n terms that can cancel to far below their size (seed
        // 5857790825329956655, D = 1, E = 3, n = 14: |mū| ≈ 1e-4 from terms
        // up to 15, the two sides 1.5e-13 apart, 1e-14 of the terms), so
        // compared at the scale of the terms.
        let terms = max_abs(mat_entries(&pa.inputs).into_iter());
        close_at(
            "mu from X̄",
            &from_inputs,
            &mu_bar,
            terms.max(max_abs(mu_bar.iter().copied())),
        )?;
    }
}
