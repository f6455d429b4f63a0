//! A sparse GP dynamics model: FITC (Snelson & Ghahramani 2006's SPGP,
//! Quiñonero-Candela & Rasmussen 2005) per output, as PILCO MATLAB's
//! `gp1`/`gp1d`/`fitc.m`, with the same zero / identity / linear prior mean
//! as [`GpModel`](super::GpModel).
//!
//! # Model
//!
//! Per output, with `M` inducing inputs `U` (shared by every output, or one
//! set per output), the FITC prior replaces the kernel matrix on the
//! training inputs by `Q_nn + Λ`, `Q_nn = K_nm K_mm⁻¹ K_mn`,
//! `Λ = diag(σ_f² - diag(Q_nn)) + σ_n² I` (the exact prior variance on the
//! diagonal). Its posterior mean and latent variance at a point `x` are
//!
//! ```text
//! f(x)   = k(x, U) β + m(x),          β  = Q_B⁻¹ K_mn Λ⁻¹ (y - m(X))
//! var(x) = σ_f² - k(x, U) iK k(U, x),  iK = K_mm⁻¹ - Q_B⁻¹,  Q_B = K_mm + K_mn Λ⁻¹ K_nm
//! ```
//!
//! with `K_mm = k(U, U) + ridge I` (PILCO: `ridge = 1e-6`, used everywhere
//! `K_mm` is; [`DEFAULT_RIDGE`]). These are the full GP's formulas with the
//! inducing inputs as support points and `(β, iK)` in place of
//! `((K + σ_n² I)⁻¹ r, (K + σ_n² I)⁻¹)`, so moment matching at a Gaussian
//! input, its derivatives and its reverse-mode cache are the full GP's code
//! run on [`SparseGpModel::parts`] (this is what PILCO's `gp1d` does too);
//! the linear mean enters through the same exact affine term.
//! `iK` is not an inverse of anything (it is a difference of two), which the
//! moment code never assumes.
//!
//! Per-output inducing sets are supported by stacking them: the support
//! points are all `E · M` inducing inputs and output `e`'s `β` and `iK` are
//! zero outside its own block, which makes every term of another output's
//! block vanish exactly. The cost is that of a model with `E · M` support
//! points; the shared layout (PILCO's default) costs `M`.
//!
//! # Conventions
//!
//! The algebra follows PILCO's Cholesky route (module `fitc`); see
//! `docs/sparse.md` for the numerical conditioning and the initialisation of
//! the inducing inputs ([`initial_inducing`]).

pub(crate) mod fitc;
pub mod train;

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::moments::GpParts;
use super::{check_hypers, check_input, residual, validate_data, GpError, MeanKind, OutputHyper};
use fitc::row_major;

/// PILCO's ridge on `K_mm` (`gp1d.m`, `fitc.m`).
pub const DEFAULT_RIDGE: f64 = 1e-6;

/// Inducing inputs: one set for all outputs, or one per output.
#[derive(Debug, Clone, PartialEq)]
pub enum Inducing {
    /// `M x D`, used by every output (PILCO's default).
    Shared(Mat<f64>),
    /// `E` sets of `M_e x D`, set `e` for output `e`.
    PerOutput(Vec<Mat<f64>>),
}

impl Inducing {
    /// The set of output `e`.
    pub fn of_output(&self, e: usize) -> Option<&Mat<f64>> {
        match self {
            Inducing::Shared(u) => Some(u),
            Inducing::PerOutput(us) => us.get(e),
        }
    }
    /// Number of inducing inputs of output `e` (0 if there is no such output).
    pub fn count(&self, e: usize) -> usize {
        self.of_output(e).map_or(0, |u| u.nrows())
    }
}

/// Posterior quantities of one output of a [`SparseGpModel`], over the
/// model's support points ([`SparseGpModel::support`]).
#[derive(Debug, Clone)]
pub struct SparsePosterior {
    /// `β = Q_B⁻¹ K_mn Λ⁻¹ (y - m(X))` (zero outside the output's own set).
    pub beta: Vec<f64>,
    /// `iK = K_mm⁻¹ - Q_B⁻¹` (zero outside the output's own block).
    pub inv_k: Mat<f64>,
    /// Jitter added to `K_mm + ridge I` by the factorisation (0 when none was needed).
    pub jitter: f64,
}

/// A trained multi-output FITC sparse GP dynamics model.
#[derive(Debug, Clone)]
pub struct SparseGpModel {
    inputs: Mat<f64>,
    targets: Mat<f64>,
    mean: MeanKind,
    hypers: Vec<OutputHyper>,
    inducing: Inducing,
    /// The support points moment matching runs over: the shared set, or the
    /// per-output sets stacked.
    support: Mat<f64>,
    /// Row offset of each output's set in `support`.
    offsets: Vec<usize>,
    ridge: f64,
    posts: Vec<SparsePosterior>,
    lsq_cache: Vec<Vec<f64>>,
}

fn check_inducing(inducing: &Inducing, d: usize, e: usize) -> Result<(), GpError> {
    let sets: Vec<&Mat<f64>> = match inducing {
        Inducing::Shared(u) => vec![u],
        Inducing::PerOutput(us) => {
            if us.len() != e {
                return Err(GpError::Dimension(format!(
                    "{} per-output inducing sets for {e} outputs",
                    us.len()
                )));
            }
            us.iter().collect()
        }
    };
    for (s, u) in sets.iter().enumerate() {
        if u.nrows() == 0 {
            return Err(GpError::Dimension(format!("inducing set {s} is empty")));
        }
        if u.ncols() != d {
            return Err(GpError::Dimension(format!(
                "inducing set {s} has {} columns for D = {d}",
                u.ncols()
            )));
        }
        crate::linalg::check_finite(u.as_ref(), "inducing inputs")
            .map_err(|err| GpError::NonFinite(err.to_string()))?;
    }
    Ok(())
}

impl SparseGpModel {
    /// Build the FITC posterior from training data, hyperparameters and
    /// inducing inputs; `ridge` is added to `K_mm` ([`DEFAULT_RIDGE`] as
    /// PILCO; 0 makes the model with `U = X` the full GP exactly).
    ///
    /// Shapes and the fixed means are checked as in
    /// [`GpModel::new`](super::GpModel::new).
    pub fn new(
        inputs: Mat<f64>,
        targets: Mat<f64>,
        mean: MeanKind,
        hypers: Vec<OutputHyper>,
        inducing: Inducing,
        ridge: f64,
    ) -> Result<Self, GpError> {
        let (n, d) = (inputs.nrows(), inputs.ncols());
        let e = targets.ncols();
        validate_data(&inputs, &targets)?;
        check_hypers(mean, &hypers, d, e)?;
        check_inducing(&inducing, d, e)?;
        if !(ridge.is_finite() && ridge >= 0.0) {
            return Err(GpError::InvalidOptions(format!(
                "the ridge on K_mm must be finite and >= 0, got {ridge}"
            )));
        }
        let (support, offsets) = match &inducing {
            Inducing::Shared(u) => (u.clone(), vec![0; e]),
            Inducing::PerOutput(us) => {
                let total: usize = us.iter().map(|u| u.nrows()).sum();
                let mut s = Mat::<f64>::zeros(total, d);
                let mut offsets = Vec::with_capacity(e);
                let mut at = 0;
                for u in us {
                    offsets.push(at);
                    for c in 0..d {
                        for i in 0..u.nrows() {
                            s[(at + i, c)] = u[(i, c)];
                        }
                    }
                    at += u.nrows();
                }
                (s, offsets)
            }
        };
        let ms = support.nrows();
        let xt = row_major(inputs.as_ref());
        let mut posts = Vec::with_capacity(e);
        for (o, h) in hypers.iter().enumerate() {
            let u = inducing
                .of_output(o)
                .ok_or_else(|| GpError::Dimension(format!("no inducing set for output {o}")))?;
            let ut = row_major(u.as_ref());
            let inv_lsq: Vec<f64> = h.lengthscales_sq().iter().map(|l| 1.0 / l).collect();
            let r = residual(&inputs, &targets, h, o);
            let sn2 = h.noise_var();
            let f = fitc::factor(o, &ut, &xt, d, &inv_lsq, h.signal_var(), sn2, ridge, &r)?;
            let ik = f.inv_k(sn2);
            let m = u.nrows();
            let (beta, inv_k) = if m == ms {
                (f.beta.clone(), ik)
            } else {
                let off = offsets[o];
                let mut beta = vec![0.0; ms];
                beta[off..off + m].copy_from_slice(&f.beta);
                let mut full = Mat::<f64>::zeros(ms, ms);
                for j in 0..m {
                    for i in 0..m {
                        full[(off + i, off + j)] = ik[(i, j)];
                    }
                }
                (beta, full)
            };
            posts.push(SparsePosterior {
                beta,
                inv_k,
                jitter: f.chol.jitter,
            });
        }
        let _ = n;
        let lsq_cache = hypers.iter().map(OutputHyper::lengthscales_sq).collect();
        Ok(Self {
            inputs,
            targets,
            mean,
            hypers,
            inducing,
            support,
            offsets,
            ridge,
            posts,
            lsq_cache,
        })
    }

    /// Training inputs (`n x D`).
    pub fn inputs(&self) -> &Mat<f64> {
        &self.inputs
    }
    /// Training targets (`n x E`).
    pub fn targets(&self) -> &Mat<f64> {
        &self.targets
    }
    /// Mean family.
    pub fn mean_kind(&self) -> MeanKind {
        self.mean
    }
    /// Hyperparameters, one entry per output.
    pub fn hypers(&self) -> &[OutputHyper] {
        &self.hypers
    }
    /// The inducing inputs.
    pub fn inducing(&self) -> &Inducing {
        &self.inducing
    }
    /// The support points of moment matching (the shared set, or the
    /// per-output sets stacked in output order).
    pub fn support(&self) -> &Mat<f64> {
        &self.support
    }
    /// Row offset of output `e`'s set in [`Self::support`].
    pub fn support_offset(&self, e: usize) -> Option<usize> {
        self.offsets.get(e).copied()
    }
    /// The ridge on `K_mm`.
    pub fn ridge(&self) -> f64 {
        self.ridge
    }
    /// Posterior quantities, one entry per output.
    pub fn posteriors(&self) -> &[SparsePosterior] {
        &self.posts
    }
    /// Number of training points.
    pub fn n(&self) -> usize {
        self.inputs.nrows()
    }
    /// Number of support points (`M` shared, `Σ_e M_e` per output).
    pub fn support_len(&self) -> usize {
        self.support.nrows()
    }
    /// Input dimension D.
    pub fn input_dim(&self) -> usize {
        self.inputs.ncols()
    }
    /// Output dimension E.
    pub fn output_dim(&self) -> usize {
        self.targets.ncols()
    }

    /// The parts moment matching needs: the support points with FITC's
    /// `β` and `iK` ([`super::moments`] runs on them unchanged).
    pub fn parts(&self) -> GpParts<'_> {
        GpParts::of_model(
            self.support.as_ref(),
            &self.hypers,
            &self.lsq_cache,
            self.posts
                .iter()
                .map(|p| (p.beta.as_slice(), p.inv_k.as_ref())),
        )
    }

    /// Moments of the outputs at `x ~ N(input.mean, input.cov)`.
    pub fn moments(
        &self,
        input: &super::GaussianInput,
        opts: super::MomentOptions,
    ) -> Result<super::Moments, GpError> {
        super::moment_match(&self.parts(), &input.mean, input.cov.as_ref(), opts)
    }

    /// Predictive mean and latent variance (no noise) of every output at a
    /// deterministic input `x` (length D).
    pub fn predict(&self, x: &[f64]) -> Result<(Vec<f64>, Vec<f64>), GpError> {
        let d = self.input_dim();
        check_input(x, d)?;
        let st = row_major(self.support.as_ref());
        let mut means = Vec::with_capacity(self.output_dim());
        let mut vars = Vec::with_capacity(self.output_dim());
        for (h, p) in self.hypers.iter().zip(&self.posts) {
            let inv_lsq: Vec<f64> = h.lengthscales_sq().iter().map(|l| 1.0 / l).collect();
            let sf2 = h.signal_var();
            let k = fitc::cross_kernel(&st, x, d, &inv_lsq, sf2);
            let m = k.nrows();
            let kc: Vec<f64> = (0..m).map(|i| k[(i, 0)]).collect();
            let mean: f64 = kc.iter().zip(&p.beta).map(|(a, b)| a * b).sum::<f64>() + h.mean_at(x);
            let mut quad = 0.0;
            for j in 0..m {
                let s: f64 = (0..m).map(|i| p.inv_k[(i, j)] * kc[i]).sum();
                quad += kc[j] * s;
            }
            means.push(mean);
            vars.push((sf2 - quad).max(0.0));
        }
        Ok((means, vars))
    }
}

/// Initial inducing inputs: `m` rows of `inputs` chosen by k-means++
/// seeding (D² sampling) in the inputs scaled by their standard deviations,
/// with a ChaCha8 stream seeded by `seed`. All rows, in order, when
/// `m >= n`.
///
/// Why this and not a uniform subset (PILCO's `randperm`) or full k-means:
/// the points are training inputs, so no inducing input sits in empty
/// space and `m = n` gives the full GP's support exactly; D² sampling
/// spreads them over the data, so a region visited by few transitions
/// (typically the newest episode's, where the policy went) still gets
/// inducing inputs, which a uniform subset leaves to chance; and it costs
/// `O(n m D)` once, against Lloyd iterations whose centres the marginal
/// likelihood moves anyway when the inducing inputs are trained.
pub fn initial_inducing(inputs: &Mat<f64>, m: usize, seed: u64) -> Result<Mat<f64>, GpError> {
    let (n, d) = (inputs.nrows(), inputs.ncols());
    if n == 0 {
        return Err(GpError::NoData);
    }
    if m == 0 {
        return Err(GpError::InvalidOptions(
            "the number of inducing inputs must be at least 1".into(),
        ));
    }
    if m >= n {
        return Ok(inputs.clone());
    }
    crate::linalg::check_finite(inputs.as_ref(), "training inputs")
        .map_err(|e| GpError::NonFinite(e.to_string()))?;
    let scale: Vec<f64> = (0..d)
        .map(|c| {
            let col: Vec<f64> = (0..n).map(|i| inputs[(i, c)]).collect();
            let s = super::train::sample_std(&col);
            if s > 0.0 {
                1.0 / s
            } else {
                1.0
            }
        })
        .collect();
    let xs: Vec<f64> = (0..n)
        .flat_map(|i| (0..d).map(move |c| (i, c)))
        .map(|(i, c)| inputs[(i, c)] * scale[c])
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut chosen = Vec::with_capacity(m);
    let mut taken = vec![false; n];
    let mut dist = vec![f64::INFINITY; n];
    let first = rng.gen_range(0..n);
    let mut last = first;
    chosen.push(first);
    taken[first] = true;
    while chosen.len() < m {
        let xl = &xs[last * d..(last + 1) * d];
        let mut total = 0.0;
        for i in 0..n {
            if taken[i] {
                dist[i] = 0.0;
                continue;
            }
            let xi = &xs[i * d..(i + 1) * d];
            let s: f64 = xi.iter().zip(xl).map(|(a, b)| (a - b) * (a - b)).sum();
            if s < dist[i] {
                dist[i] = s;
            }
            total += dist[i];
        }
        let next = if total > 0.0 && total.is_finite() {
            let mut t = rng.gen_range(0.0..total);
            let mut pick = None;
            for i in 0..n {
                if taken[i] {
                    continue;
                }
                if t < dist[i] {
                    pick = Some(i);
                    break;
                }
                t -= dist[i];
            }
            // Rounding in the running subtraction can overshoot: take the
            // last untaken point then.
            pick.or_else(|| (0..n).rev().find(|&i| !taken[i]))
        } else {
            // Only duplicates of chosen points are left.
            (0..n).find(|&i| !taken[i])
        };
        let Some(next) = next else { break };
        taken[next] = true;
        chosen.push(next);
        last = next;
    }
    Ok(Mat::from_fn(chosen.len(), d, |i, c| inputs[(chosen[i], c)]))
}
