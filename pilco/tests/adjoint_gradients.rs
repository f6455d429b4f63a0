//! The reverse-sweep gradient ([`Propagator::value_adjoint`]) against the
//! forward-mode chain rule ([`Propagator::value`], itself checked against
//! finite differences in `policy_gradients.rs`), in property tests over
//! random problems:
//!
//! * random plant structures (angles or not, random policy and model
//!   inputs, direct and difference targets), every mean function, linear
//!   and RBF controllers with and without the squash, random costs,
//!   horizons, costing conventions and discounts;
//! * the valve shape: 2 states, 1 action, direct targets, linear-mean GP,
//!   squashed RBF policy;
//! * the Robotino shape: 9 states, 9 actions, n = 40..200, RBF policy.
//!
//! Both gradients are analytic and share only the forward values; they sum
//! the same terms in a different order, so they agree to rounding:
//! `max |adjoint - forward| ≤ 1e-10 · max |forward|`. `J` and the
//! trajectory must agree to `1e-11 · max(scale, 1)`: the same formulas,
//! but the cross-covariances are summed in another order (a matrix
//! product), and the GP variance `σ_f² - tr((K + σ_n² I)⁻¹ Q) + ...`
//! cancels: its rounding is relative to `σ_f² ~ 1`, not to the variance
//! (~1e-3 after a few steps), and ~1e3 ε at these noise levels. Horizons have at least two
//! steps, so that some costed state depends on the policy.
//!
//! A dynamics model without a [`MomentCache`](pilco::gp::MomentCache)
//! (the default [`Dynamics::moments_with_cache`]) takes the
//! transposed-Jacobian path; it is checked too.

//! Half of the random problems (by seed) run on the FITC sparse model
//! built on the same data and hyperparameters
//! (`common::random::full_or_sparse`): propagation and its gradients are
//! the same code on either model.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::random::{full_or_sparse, normal, random_gp, random_spd};
use faer::{Col, Mat, MatRef};
use pilco::controller::{Controller, LinearController, RbfController, Squashed};
use pilco::cost::{Cost, SaturatingCost, SaturatingSum};
use pilco::gp::{DynamicsModel, GaussianInput, GpError, MeanKind, Moments};
use pilco::propagate::{
    AugmentedCost, CostedStates, Dynamics, Horizon, PlantSpec, PlantStructure, Propagator,
};
use proptest::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const GRAD_TOL: f64 = 1e-10;
const VALUE_TOL: f64 = 1e-11;

/// A model that hides its cache: the sweep falls back to its Jacobians.
struct NoCache<'a>(&'a DynamicsModel);

impl Dynamics for NoCache<'_> {
    fn input_dim(&self) -> usize {
        self.0.input_dim()
    }
    fn output_dim(&self) -> usize {
        self.0.output_dim()
    }
    fn moments(
        &self,
        mean: &[f64],
        cov: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<Moments, GpError> {
        Dynamics::moments(self.0, mean, cov, derivatives)
    }
}

struct Problem {
    what: String,
    structure: PlantStructure,
    gp: DynamicsModel,
    ctrl: Box<dyn Controller>,
    cost: Box<dyn Cost>,
    initial: GaussianInput,
    horizon: Horizon,
}

fn subset(rng: &mut ChaCha8Rng, n: usize, min: usize) -> Vec<usize> {
    let mut all: Vec<usize> = (0..n).collect();
    all.shuffle(rng);
    let k = rng.gen_range(min..=n);
    all.truncate(k);
    all
}

/// An RBF network with `nc` centres at least one length scale apart (see
/// `policy_gradients.rs`: nearly coincident centres make it ill-conditioned).
fn random_rbf(rng: &mut ChaCha8Rng, nc: usize, dp: usize, f: usize) -> RbfController {
    let log_ls: Mat<f64> = Mat::from_fn(f, dp, |_, _| rng.gen_range(-0.3..0.7));
    let max_ls: Vec<f64> = (0..dp)
        .map(|c| (0..f).map(|a| log_ls[(a, c)].exp()).fold(0.0, f64::max))
        .collect();
    let mut centres: Vec<Vec<f64>> = Vec::with_capacity(nc);
    // Centres near the states (|m_0| ~ 0.5) so that the policy matters.
    let spread = if dp <= 3 { 1.5 } else { 0.7 };
    while centres.len() < nc {
        let c: Vec<f64> = (0..dp).map(|_| spread * normal(rng)).collect();
        let far = centres.iter().all(|o| {
            (0..dp)
                .map(|k| ((c[k] - o[k]) / max_ls[k]).powi(2))
                .sum::<f64>()
                >= 1.0
        });
        if far {
            centres.push(c);
        }
    }
    let centres = Mat::from_fn(nc, dp, |i, k| centres[i][k]);
    let targets = Mat::from_fn(nc, f, |_, _| 0.7 * normal(rng));
    RbfController::new(centres, targets, log_ls).unwrap()
}

fn random_controller(rng: &mut ChaCha8Rng, dp: usize, f: usize) -> (String, Box<dyn Controller>) {
    let u_max: Vec<f64> = (0..f).map(|_| rng.gen_range(0.5..3.0)).collect();
    let linear = |rng: &mut ChaCha8Rng| {
        let w = Mat::from_fn(f, dp, |_, _| 0.7 * normal(rng));
        let b = (0..f).map(|_| 0.5 * normal(rng)).collect();
        LinearController::new(w, b).unwrap()
    };
    let nc = rng.gen_range(2..6);
    match rng.gen_range(0..4) {
        0 => ("linear".into(), Box::new(linear(rng))),
        1 => (
            "squashed linear".into(),
            Box::new(Squashed::new(linear(rng), u_max).unwrap()),
        ),
        2 => ("rbf".into(), Box::new(random_rbf(rng, nc, dp, f))),
        _ => (
            "squashed rbf".into(),
            Box::new(Squashed::new(random_rbf(rng, nc, dp, f), u_max).unwrap()),
        ),
    }
}

fn random_saturating(rng: &mut ChaCha8Rng, d: usize) -> SaturatingCost {
    if d > 1 && rng.gen_bool(0.3) {
        let idx = subset(rng, d, 1);
        let k = idx.len();
        let z = Col::from_fn(k, |_| normal(rng));
        let w = random_spd(rng, k, 1.0, 0.1);
        SaturatingCost::on_subset(d, &idx, z.as_ref(), w.as_ref()).unwrap()
    } else {
        let z = Col::from_fn(d, |_| normal(rng));
        let w = random_spd(rng, d, 1.0 / d as f64, 0.1 / d as f64);
        SaturatingCost::new(z, w).unwrap()
    }
}

fn random_cost(rng: &mut ChaCha8Rng, d: usize, angles: &[usize]) -> (String, Box<dyn Cost>) {
    if !angles.is_empty() && rng.gen_bool(0.5) {
        let aug = d + 2 * angles.len();
        let inner = random_saturating(rng, aug);
        return (
            "augmented".into(),
            Box::new(AugmentedCost::new(d, angles.to_vec(), inner).unwrap()),
        );
    }
    if rng.gen_bool(0.3) {
        let terms = vec![random_saturating(rng, d), random_saturating(rng, d)];
        return ("sum".into(), Box::new(SaturatingSum::new(terms).unwrap()));
    }
    ("saturating".into(), Box::new(random_saturating(rng, d)))
}

fn random_horizon(rng: &mut ChaCha8Rng, max_steps: usize) -> Horizon {
    let costed = [
        CostedStates::Propagated,
        CostedStates::BeforePropagation,
        CostedStates::All,
    ][rng.gen_range(0..3)];
    Horizon {
        steps: rng.gen_range(2..=max_steps.max(2)),
        costed,
        discount: if rng.gen_bool(0.5) {
            1.0
        } else {
            rng.gen_range(0.8..1.0)
        },
    }
}

fn random_problem(seed: u64) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = rng.gen_range(1..=3);
    let f = rng.gen_range(1..=2);
    let angles = if d >= 2 && rng.gen_bool(0.5) {
        vec![rng.gen_range(0..d)]
    } else {
        vec![]
    };
    let aug = d + 2 * angles.len();
    let poli = subset(&mut rng, aug, 1);
    let mut mean = [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear][rng.gen_range(0..3)];
    let mut dyni = subset(&mut rng, aug, 0);
    if mean == MeanKind::Identity && rng.gen_bool(0.5) {
        dyni = (0..d).collect();
    }
    if mean == MeanKind::Identity && dyni.len() + f < d {
        mean = MeanKind::Linear;
    }
    let difi = subset(&mut rng, d, 0);
    let structure = PlantStructure::new(
        d,
        PlantSpec {
            angles: angles.clone(),
            policy_inputs: Some(poli.clone()),
            dynamics_inputs: Some(dyni.clone()),
            difference_targets: difi.clone(),
        },
    )
    .unwrap();
    let n = rng.gen_range(10..25);
    let gp = full_or_sparse(random_gp(&mut rng, n, dyni.len() + f, d, mean), seed);
    let kind = gp.kind();
    let (ctrl_kind, ctrl) = random_controller(&mut rng, poli.len(), f);
    let (cost_kind, cost) = random_cost(&mut rng, d, &angles);
    let m0: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
    let s0 = random_spd(&mut rng, d, 0.1, 0.01);
    let horizon = random_horizon(&mut rng, 5);
    Problem {
        what: format!(
            "seed {seed}: D={d} F={f} angles={angles:?} poli={poli:?} dyni={dyni:?} \
             difi={difi:?} {mean:?} {kind} GP, {ctrl_kind} controller, {cost_kind} cost, {horizon:?}"
        ),
        structure,
        gp,
        ctrl,
        cost,
        initial: GaussianInput::new(m0, s0),
        horizon,
    }
}

/// Direct targets, controller and model see the state: the valve and
/// Robotino wiring, with a linear-mean GP and an RBF policy.
fn direct_problem(
    seed: u64,
    d: usize,
    f: usize,
    n: usize,
    nc: usize,
    squash: bool,
    max_steps: usize,
) -> Problem {
    shaped_problem(
        seed,
        Shape {
            d,
            f,
            n,
            nc,
            squash,
            linear: false,
            mean: MeanKind::Linear,
            max_steps,
        },
    )
}

/// The shape of a [`shaped_problem`]: `d` states, `f` actions, a GP with
/// prior mean `mean` on `n` transitions, an RBF policy with `nc` centres or
/// (`linear`) a linear one, squashed or not, horizons up to `max_steps`.
#[derive(Debug, Clone, Copy)]
struct Shape {
    d: usize,
    f: usize,
    n: usize,
    nc: usize,
    squash: bool,
    linear: bool,
    mean: MeanKind,
    max_steps: usize,
}

/// As [`direct_problem`] with any mean function and an RBF (`nc` centres)
/// or linear policy, squashed or not.
fn shaped_problem(seed: u64, shape: Shape) -> Problem {
    let Shape {
        d,
        f,
        n,
        nc,
        squash,
        linear,
        mean,
        max_steps,
    } = shape;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let structure = PlantStructure::direct(d).unwrap();
    let gp = full_or_sparse(random_gp(&mut rng, n, d + f, d, mean), seed);
    let kind = gp.kind();
    let u_max: Vec<f64> = (0..f).map(|_| rng.gen_range(0.5..3.0)).collect();
    let ctrl: Box<dyn Controller> = match (linear, squash) {
        (true, sq) => {
            let w = Mat::from_fn(f, d, |_, _| 0.7 * normal(&mut rng) / (d as f64).sqrt());
            let b = (0..f).map(|_| 0.5 * normal(&mut rng)).collect();
            let lin = LinearController::new(w, b).unwrap();
            if sq {
                Box::new(Squashed::new(lin, u_max).unwrap())
            } else {
                Box::new(lin)
            }
        }
        (false, true) => Box::new(Squashed::new(random_rbf(&mut rng, nc, d, f), u_max).unwrap()),
        (false, false) => Box::new(random_rbf(&mut rng, nc, d, f)),
    };
    let ctrl_kind = match (linear, squash) {
        (true, true) => "squashed linear",
        (true, false) => "linear",
        (false, true) => "squashed rbf",
        (false, false) => "rbf",
    };
    let cost = Box::new(random_saturating(&mut rng, d));
    let m0: Vec<f64> = (0..d).map(|_| 0.5 * normal(&mut rng)).collect();
    let s0 = random_spd(&mut rng, d, 0.1, 0.01);
    let horizon = random_horizon(&mut rng, max_steps);
    Problem {
        what: format!(
            "seed {seed}: direct D={d} F={f} n={n} nc={nc} {ctrl_kind} controller, {mean:?} {kind} GP, \
             {horizon:?}"
        ),
        structure,
        gp,
        ctrl,
        cost,
        initial: GaussianInput::new(m0, s0),
        horizon,
    }
}

fn max_abs(v: impl Iterator<Item = f64>) -> f64 {
    v.fold(0.0, |a, x| a.max(x.abs()))
}

fn check_with<Dy: Dynamics>(p: &Problem, dynamics: &Dy) -> Result<(), TestCaseError> {
    let prop = Propagator::new(&p.structure, dynamics, &*p.ctrl).unwrap();
    let fwd = prop.value(&p.initial, &p.horizon, &*p.cost, true).unwrap();
    let adj = prop
        .value_adjoint(&p.initial, &p.horizon, &*p.cost)
        .unwrap();
    let what = &p.what;
    prop_assert!(
        (fwd.value - adj.value).abs() <= VALUE_TOL * fwd.value.abs().max(1e-3),
        "{what}: J {} vs {}",
        fwd.value,
        adj.value
    );
    prop_assert_eq!(fwd.expected_costs.len(), adj.expected_costs.len());
    for (t, (sf, sa)) in fwd.covs.iter().zip(&adj.covs).enumerate() {
        let scale = max_abs(
            sf.col_iter()
                .flat_map(|c| c.iter().copied().collect::<Vec<_>>()),
        );
        let d = sf.nrows();
        let err = max_abs((0..d * d).map(|k| sf[(k % d, k / d)] - sa[(k % d, k / d)]));
        prop_assert!(
            err <= VALUE_TOL * scale.max(1.0),
            "{what}: S_{t} differs by {err:e}"
        );
        let em = max_abs(fwd.means[t].iter().zip(&adj.means[t]).map(|(a, b)| a - b));
        prop_assert!(em <= VALUE_TOL * max_abs(fwd.means[t].iter().copied()).max(1.0));
    }
    let gf = fwd.gradient.unwrap();
    let ga = adj.gradient.unwrap();
    prop_assert_eq!(gf.len(), ga.len());
    let scale = max_abs(gf.iter().copied());
    let err = max_abs(gf.iter().zip(&ga).map(|(a, b)| a - b));
    prop_assert!(scale > 1e-8, "{what}: degenerate gradient {scale:e}");
    prop_assert!(
        err <= GRAD_TOL * scale,
        "{what}: adjoint vs forward gradient {err:e} (scale {scale:e}, rel {:e})",
        err / scale
    );
    Ok(())
}

fn check(p: &Problem) -> Result<(), TestCaseError> {
    check_with(p, &p.gp)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn adjoint_equals_forward_on_random_structures(seed in any::<u64>()) {
        check(&random_problem(seed))?;
    }

    #[test]
    fn adjoint_without_cache_equals_forward(seed in any::<u64>()) {
        let p = random_problem(seed);
        check_with(&p, &NoCache(&p.gp))?;
    }

    #[test]
    fn adjoint_equals_forward_at_valve_shape(
        seed in any::<u64>(),
        n in 20usize..80,
        nc in 2usize..12,
        squash in any::<bool>(),
    ) {
        check(&direct_problem(seed, 2, 1, n, nc, squash, 15))?;
    }
}

proptest! {
    // The forward oracle carries 9 + 81 + P tangent columns through
    // E² x D² Jacobians: a few cases, short horizons.
    #![proptest_config(ProptestConfig { cases: 4, ..ProptestConfig::default() })]

    #[test]
    fn adjoint_equals_forward_at_robotino_shape(
        seed in any::<u64>(),
        n in 40usize..=200,
        nc in 5usize..20,
    ) {
        check(&direct_problem(seed, 9, 9, n, nc, false, 3))?;
    }
}

const MEANS: [MeanKind; 3] = [MeanKind::Zero, MeanKind::Identity, MeanKind::Linear];

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, ..ProptestConfig::default() })]

    /// Every controller kind (RBF or linear, squashed or not) with every
    /// mean function at the valve shape (2 states, 1 action).
    #[test]
    fn adjoint_equals_forward_at_valve_shape_every_controller_and_mean(
        seed in any::<u64>(),
        n in 20usize..80,
        nc in 2usize..12,
        kind in 0usize..4,
        mean in 0usize..3,
    ) {
        let p = shaped_problem(seed, Shape {
            d: 2,
            f: 1,
            n,
            nc,
            squash: kind % 2 == 1,
            linear: kind >= 2,
            mean: MEANS[mean],
            max_steps: 15,
        });
        check(&p)?;
    }
}

proptest! {
    // As the Robotino case above: the forward oracle is slow at this size.
    #![proptest_config(ProptestConfig { cases: 6, ..ProptestConfig::default() })]

    /// Every controller kind with every mean function at the Robotino shape
    /// (9 states, 9 actions, D = 18 GP inputs).
    #[test]
    fn adjoint_equals_forward_at_robotino_shape_every_controller_and_mean(
        seed in any::<u64>(),
        n in 40usize..=120,
        nc in 5usize..=20,
        kind in 0usize..4,
        mean in 0usize..3,
    ) {
        let p = shaped_problem(seed, Shape {
            d: 9,
            f: 9,
            n,
            nc,
            squash: kind % 2 == 1,
            linear: kind >= 2,
            mean: MEANS[mean],
            max_steps: 2,
        });
        check(&p)?;
    }
}

/// Spreading the output pairs over threads changes nothing, bit for bit:
/// at the Robotino shape (n = 200, 45 pairs: enough work for up to 6
/// threads) for 2 and 3 threads, adjoint and forward mode; at the valve
/// shape the pairs stay on the calling thread whatever is asked.
#[test]
fn thread_counts_give_the_same_bits() {
    for (d, f, n, nc, steps) in [(9, 9, 200, 10, 2), (2, 1, 75, 10, 15)] {
        let p = shaped_problem(
            11,
            Shape {
                d,
                f,
                n,
                nc,
                squash: true,
                linear: false,
                mean: MeanKind::Linear,
                max_steps: steps,
            },
        );
        let run = |threads: usize| {
            let prop = Propagator::new(&p.structure, &p.gp, &*p.ctrl)
                .unwrap()
                .with_threads(threads);
            let adj = prop
                .value_adjoint(&p.initial, &p.horizon, &*p.cost)
                .unwrap();
            let fwd = prop.value(&p.initial, &p.horizon, &*p.cost, true).unwrap();
            let bits = |v: f64| v.to_bits();
            let mut out = vec![bits(adj.value), bits(fwd.value)];
            out.extend(adj.gradient.unwrap().iter().map(|&v| bits(v)));
            out.extend(fwd.gradient.unwrap().iter().map(|&v| bits(v)));
            for s in &adj.covs {
                out.extend((0..d * d).map(|k| bits(s[(k % d, k / d)])));
            }
            out
        };
        let one = run(1);
        for threads in [2, 3] {
            assert_eq!(run(threads), one, "{} with {threads} threads", p.what);
        }
    }
}
