//! Training of the FITC sparse model: the FITC negative log marginal
//! likelihood, its gradient with respect to the hyperparameters, the linear
//! mean's weights and the inducing inputs, and [`train_sparse`].
//!
//! # Objective
//!
//! Per output, with the θ layout of [`crate::gp::train`] and `C = Q_nn + Λ`:
//!
//! ```text
//! nlml = ½ rᵀ C⁻¹ r + ½ log|C| + ½ n log 2π,
//! log|C| = 2 Σ log A_m,ii - M log σ_n² + Σ log λ_i
//! ```
//!
//! (PILCO's `fitc.m`), plus the same optional `hypCurb` penalty and mean
//! prior as the full GP's objective.
//!
//! # Gradient
//!
//! With `α = C⁻¹ r = Λ⁻¹ (r - K_nm β)`, `W = C⁻¹ - ααᵀ`, `w = diag W`,
//! `W̃ = W - diag(w)`, `P = K_mm⁻¹ K_mn` and `B = Q_B⁻¹ K_mn Λ⁻¹ = P C⁻¹`
//! (Woodbury), the derivative of the likelihood part is `½ tr(W dC)` with
//! `dC = dQ_nn + diag(dσ_f² + dσ_n² - diag dQ_nn)`, which gives, treating
//! the entries of `K_mn` and `K_mm` as independent,
//!
//! ```text
//! ∂/∂K_mn = P W̃ = B - (Pα) αᵀ - P diag(w)        (M x n)
//! ∂/∂K_mm = -½ P W̃ Pᵀ = -½ (∂/∂K_mn) Pᵀ           (M x M)
//! ∂/∂σ_f², ∂/∂σ_n² (through Λ) = ½ Σ_i w_i,   w_i = 1/λ_i - (Σ_k K_mn,ki B_ki)/λ_i - α_i²
//! ```
//!
//! and the chain rule through the SE kernel (`∂k/∂log ℓ_c = k (a_c-b_c)²/ℓ_c²`,
//! `∂k/∂a_c = -k (a_c-b_c)/ℓ_c²`) reduces every sum over `(i, j)` to row
//! sums and one `M x n` times `n x D` product. The mean's weights enter
//! through `r` only: `∂/∂a = -Xᵀα`, `∂/∂b = -Σ α`. One evaluation costs
//! about `6 M² n` flops per output (two triangular solves with `L`, the
//! lower triangles of the symmetric `V_s V_sᵀ` and `(∂/∂K_mn) Pᵀ`, and the
//! product that forms `B`), no `n x n` matrix; the outputs run on
//! [`SparseTrainOptions::threads`] threads.
//!
//! # Training ([`train_sparse`])
//!
//! 1. Inducing inputs: [`initial_inducing`] (k-means++ seeding).
//! 2. Hyperparameters and mean: the full GP's [`train`](crate::gp::train::train)
//!    on a seeded uniform subset of at most [`SparseTrainOptions::hyper_subset`] points
//!    (PILCO's `train.m` also trains the hyperparameters on the full GP
//!    first, then the pseudo-inputs).
//! 3. Joint refinement of every output's θ and the shared inducing inputs on
//!    the summed FITC objective (L-BFGS, [`SparseTrainOptions::line_searches`]
//!    line searches; 0 skips it), the noise floors clamped as in
//!    [`train`](crate::gp::train::train).

use std::time::Instant;

use faer::{Mat, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::fitc::{self, row_major};
use super::{initial_inducing, Inducing, SparseGpModel, DEFAULT_RIDGE};
use crate::gp::train::{
    clamp_noise, column, hyper_from_theta, init_theta, log_noise_floor, theta_from_hyper,
    theta_len, train_threads, HypPenalty, NlmlValue, OutputObjective, OutputTrainReport,
    TrainOptions, TrainReport, HALF_LOG_2PI,
};
use crate::gp::{validate_data, GpError, MeanKind};
use crate::optim::{self, Method, Objective, OptimOptions};

/// The FITC training objective of one output with its data.
#[derive(Debug, Clone)]
pub struct FitcProblem {
    /// The data, θ layout, mean, penalty and mean prior, as the full GP's.
    core: OutputObjective,
    /// Inputs, row-major, centred on their mean `x̄` (distances are
    /// unchanged; the sums of the length-scale gradient lose less to
    /// cancellation).
    xc: Vec<f64>,
    xbar: Vec<f64>,
    ridge: f64,
}

impl FitcProblem {
    /// The objective of output `output` (`targets` is its column) with the
    /// ridge `ridge` on `K_mm` ([`DEFAULT_RIDGE`] as PILCO).
    pub fn new(
        inputs: &Mat<f64>,
        targets: &[f64],
        mean: MeanKind,
        output: usize,
        penalty: Option<HypPenalty>,
        ridge: f64,
    ) -> Result<Self, GpError> {
        let core = OutputObjective::new(inputs, targets, mean, output, penalty)?;
        if !(ridge.is_finite() && ridge >= 0.0) {
            return Err(GpError::InvalidOptions(format!(
                "the ridge on K_mm must be finite and >= 0, got {ridge}"
            )));
        }
        let (n, d) = (core.n, core.d);
        let xbar: Vec<f64> = (0..d)
            .map(|c| (0..n).map(|i| inputs[(i, c)]).sum::<f64>() / n as f64)
            .collect();
        let mut xc = core.xt.clone();
        for row in xc.chunks_exact_mut(d) {
            for (v, m) in row.iter_mut().zip(&xbar) {
                *v -= m;
            }
        }
        Ok(Self {
            core,
            xc,
            xbar,
            ridge,
        })
    }

    /// The Gaussian prior on the linear mean's weights of
    /// [`crate::gp::train::NlmlProblem::with_mean_prior`].
    pub fn with_mean_prior(
        mut self,
        inputs: &Mat<f64>,
        targets: &[f64],
        scale: f64,
    ) -> Result<Self, GpError> {
        self.core = self.core.with_mean_prior(inputs, targets, scale)?;
        Ok(self)
    }

    /// Length of θ.
    pub fn dim(&self) -> usize {
        self.core.dim()
    }

    /// Objective at θ and inducing inputs `u` (`M x D`, row-major). The
    /// gradient of `nlml + penalty` w.r.t. θ is written to `grad_theta`;
    /// the gradient w.r.t. `u` (row-major) is *added* to `grad_u` when given.
    pub fn eval(
        &self,
        theta: &[f64],
        u: &[f64],
        grad_theta: &mut [f64],
        grad_u: Option<&mut [f64]>,
    ) -> Result<NlmlValue, GpError> {
        self.core.check_theta(theta, grad_theta)?;
        let (n, d) = (self.core.n, self.core.d);
        if u.is_empty() || !u.len().is_multiple_of(d) {
            return Err(GpError::Dimension(format!(
                "inducing inputs of {} values for D = {d}",
                u.len()
            )));
        }
        let m = u.len() / d;
        if let Some(g) = &grad_u {
            if g.len() != u.len() {
                return Err(GpError::Dimension(format!(
                    "inducing gradient of length {} for {} values",
                    g.len(),
                    u.len()
                )));
            }
        }
        if u.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("inducing inputs".into()));
        }
        let inv_lsq: Vec<f64> = (0..d).map(|c| (-2.0 * theta[c]).exp()).collect();
        let sf2 = (2.0 * theta[d]).exp();
        let sn2 = (2.0 * theta[d + 1]).exp();
        let mut uc = u.to_vec();
        for row in uc.chunks_exact_mut(d) {
            for (v, mu) in row.iter_mut().zip(&self.xbar) {
                *v -= mu;
            }
        }
        let mut r = vec![0.0; n];
        self.core.residual(theta, &mut r);
        let f = fitc::factor(
            self.core.output,
            &uc,
            &self.xc,
            d,
            &inv_lsq,
            sf2,
            sn2,
            self.ridge,
            &r,
        )?;
        // α = Λ⁻¹ (r - K_nm β).
        let mut alpha = vec![0.0; n];
        let mut fit = 0.0;
        let mut log_lambda = 0.0;
        for j in 0..n {
            let kb: f64 = f
                .kmn
                .col_as_slice(j)
                .iter()
                .zip(&f.beta)
                .map(|(k, b)| k * b)
                .sum();
            alpha[j] = (r[j] - kb) / f.lambda[j];
            fit += r[j] * alpha[j];
            log_lambda += f.lambda[j].ln();
        }
        let nlml = 0.5 * fit + f.log_det_am - 0.5 * m as f64 * sn2.ln()
            + 0.5 * log_lambda
            + n as f64 * HALF_LOG_2PI;
        if !nlml.is_finite() {
            return Err(GpError::NonFinite(format!("FITC nlml = {nlml}")));
        }

        // ∂/∂K_mn = B - γ αᵀ - P diag(w), γ = P α, built in B's buffer.
        let mut g_mn = f.qb_inv_kmn_lambda_inv();
        let p_mat = f.kmm_inv_kmn();
        let mut w = vec![0.0; n];
        let mut sum_w = 0.0;
        for j in 0..n {
            let kb: f64 = f
                .kmn
                .col_as_slice(j)
                .iter()
                .zip(g_mn.col_as_slice(j))
                .map(|(k, b)| k * b)
                .sum();
            w[j] = (1.0 - kb) / f.lambda[j] - alpha[j] * alpha[j];
            sum_w += w[j];
        }
        let mut gamma = vec![0.0; m];
        for j in 0..n {
            let aj = alpha[j];
            for (g, pv) in gamma.iter_mut().zip(p_mat.col_as_slice(j)) {
                *g += pv * aj;
            }
        }
        for j in 0..n {
            let (aj, wj) = (alpha[j], w[j]);
            let pc = p_mat.col_as_slice(j);
            for ((g, gm), pv) in g_mn.col_as_slice_mut(j).iter_mut().zip(&gamma).zip(pc) {
                *g -= gm * aj + pv * wj;
            }
        }
        // ∂/∂K_mm = -½ P W̃ Pᵀ = -½ (∂/∂K_mn) Pᵀ: symmetric, so only its
        // lower triangle is multiplied out (half the M² n of the product).
        let mut g_mm = Mat::<f64>::zeros(m, m);
        fitc::lower_product(g_mm.as_mut(), g_mn.as_ref(), p_mat.transpose(), -0.5);
        // H = ∂/∂K_mn ∘ K_mn, H2 = ∂/∂K_mm ∘ (K_mm without ridge and jitter),
        // with their row and column sums.
        let mut h = g_mn;
        let mut rows_h = vec![0.0; m];
        let mut cols_h = vec![0.0; n];
        for j in 0..n {
            let mut s = 0.0;
            for ((hv, k), rs) in h
                .col_as_slice_mut(j)
                .iter_mut()
                .zip(f.kmn.col_as_slice(j))
                .zip(rows_h.iter_mut())
            {
                *hv *= k;
                *rs += *hv;
                s += *hv;
            }
            cols_h[j] = s;
        }
        let sum_h: f64 = cols_h.iter().sum();
        let mut h2 = g_mm;
        let mut rows_h2 = vec![0.0; m];
        for j in 0..m {
            for i in 0..m {
                let k = if i == j { sf2 } else { f.kmm[(i, j)] };
                h2[(i, j)] *= k;
                rows_h2[i] += h2[(i, j)];
            }
        }
        let sum_h2: f64 = rows_h2.iter().sum();
        let xmat = MatRef::from_row_major_slice(&self.xc, n, d);
        let umat = MatRef::from_row_major_slice(&uc, m, d);
        let hx = &h * xmat;
        let h2u = &h2 * umat;
        for c in 0..d {
            let mut s = 0.0;
            for i in 0..m {
                let ui = umat[(i, c)];
                s += ui * ui * (rows_h[i] + 2.0 * rows_h2[i])
                    - 2.0 * ui * (hx[(i, c)] + h2u[(i, c)]);
            }
            for j in 0..n {
                let xj = xmat[(j, c)];
                s += cols_h[j] * xj * xj;
            }
            grad_theta[c] = s * inv_lsq[c];
        }
        grad_theta[d] = 2.0 * (sum_h + sum_h2) + sf2 * sum_w;
        grad_theta[d + 1] = sn2 * sum_w;
        self.core.mean_grad(&alpha, grad_theta);
        if let Some(gu) = grad_u {
            for i in 0..m {
                for c in 0..d {
                    let ui = umat[(i, c)];
                    gu[i * d + c] -= inv_lsq[c]
                        * ((ui * rows_h[i] - hx[(i, c)]) + 2.0 * (ui * rows_h2[i] - h2u[(i, c)]));
                }
            }
        }
        let penalty = self.core.penalty(theta, grad_theta);
        Ok(NlmlValue { nlml, penalty })
    }
}

/// Options of [`train_sparse`].
#[derive(Debug, Clone, PartialEq)]
pub struct SparseTrainOptions {
    /// Number of inducing inputs `M` (shared by the outputs).
    pub inducing: usize,
    /// Ridge on `K_mm` ([`DEFAULT_RIDGE`]).
    pub ridge: f64,
    /// The hyperparameters are first trained on the full GP of a seeded
    /// uniform subset of at most this many points.
    pub hyper_subset: usize,
    /// Line searches of the joint FITC refinement of θ and the inducing
    /// inputs (0: none).
    pub line_searches: usize,
    /// Whether the refinement moves the inducing inputs (else only θ).
    pub optimise_inducing: bool,
    /// Threads over the outputs, in the subset training
    /// ([`train_threads`]) and in the refinement's evaluations (results do
    /// not depend on it; the learner passes its `[policy] threads`).
    pub threads: usize,
    /// Seed of the subset and of the inducing inputs.
    pub seed: u64,
    /// Options of the full-GP hyperparameter training (also the penalty,
    /// noise floors and mean prior of the refinement).
    pub base: TrainOptions,
}

impl Default for SparseTrainOptions {
    fn default() -> Self {
        Self {
            inducing: 200,
            ridge: DEFAULT_RIDGE,
            hyper_subset: 200,
            line_searches: 5,
            optimise_inducing: true,
            threads: 1,
            seed: 0,
            base: TrainOptions {
                max_line_searches: 100,
                max_evals: 1000,
                ..TrainOptions::default()
            },
        }
    }
}

/// A seeded uniform subset of `k` of `0..n` (partial Fisher-Yates), sorted.
fn uniform_subset(n: usize, k: usize, seed: u64) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    if k >= n {
        return idx;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1);
    for i in 0..k {
        let j = rng.gen_range(i..n);
        idx.swap(i, j);
    }
    idx.truncate(k);
    idx.sort_unstable();
    idx
}

/// One output's value, θ gradient and inducing-input gradient.
type OutputEval = (NlmlValue, Vec<f64>, Vec<f64>);

/// The summed FITC objective over outputs and shared inducing inputs:
/// `z = [θ_0, .., θ_{E-1}, vec_rowmajor(U)]`.
struct JointObjective<'a> {
    problems: &'a [FitcProblem],
    p: usize,
    m: usize,
    d: usize,
    optimise_inducing: bool,
    u_fixed: Vec<f64>,
    /// Per output: index of log σ_n in z and its floor.
    floors: Vec<f64>,
    threads: usize,
    /// The latest evaluation: `z`, per-output values and gradient (the
    /// optimiser's result is usually its last point, which is then not
    /// evaluated again).
    last: Option<(Vec<f64>, Vec<NlmlValue>, Vec<f64>)>,
}

impl JointObjective<'_> {
    fn dim(&self) -> usize {
        self.problems.len() * self.p
            + if self.optimise_inducing {
                self.m * self.d
            } else {
                0
            }
    }

    /// Per-output values at z (clamped noise), the gradient written to `grad`.
    fn values(&mut self, z: &[f64], grad: &mut [f64]) -> Result<Vec<NlmlValue>, GpError> {
        if let Some((lz, lv, lg)) = &self.last {
            let same =
                lz.len() == z.len() && lz.iter().zip(z).all(|(a, b)| a.to_bits() == b.to_bits());
            if same && lg.len() == grad.len() {
                grad.copy_from_slice(lg);
                return Ok(lv.clone());
            }
        }
        let vals = self.evaluate(z, grad)?;
        self.last = Some((z.to_vec(), vals.clone(), grad.to_vec()));
        Ok(vals)
    }

    fn evaluate(&self, z: &[f64], grad: &mut [f64]) -> Result<Vec<NlmlValue>, GpError> {
        let (p, e) = (self.p, self.problems.len());
        let d = self.d;
        let u: &[f64] = if self.optimise_inducing {
            &z[e * p..]
        } else {
            &self.u_fixed
        };
        let one = |o: usize| -> Result<OutputEval, GpError> {
            let mut theta = z[o * p..(o + 1) * p].to_vec();
            let clamped = clamp_noise(&mut theta[d + 1], self.floors[o]);
            let mut g = vec![0.0; p];
            let mut gu = vec![0.0; if self.optimise_inducing { u.len() } else { 0 }];
            let v = self.problems[o].eval(
                &theta,
                u,
                &mut g,
                if self.optimise_inducing {
                    Some(&mut gu)
                } else {
                    None
                },
            )?;
            if clamped {
                g[d + 1] = 0.0;
            }
            Ok((v, g, gu))
        };
        let results =
            crate::threads::map_indexed(e, self.threads, one).map_err(|_| GpError::Training {
                output: 0,
                reason: "a FITC evaluation thread panicked".into(),
            })?;
        grad.iter_mut().for_each(|g| *g = 0.0);
        let mut vals = Vec::with_capacity(e);
        for (o, res) in results.into_iter().enumerate() {
            let (v, g, gu) = res?;
            grad[o * p..(o + 1) * p].copy_from_slice(&g);
            if self.optimise_inducing {
                for (a, b) in grad[e * p..].iter_mut().zip(&gu) {
                    *a += b;
                }
            }
            vals.push(v);
        }
        Ok(vals)
    }
}

impl Objective for JointObjective<'_> {
    type Error = GpError;
    fn dim(&self) -> usize {
        JointObjective::dim(self)
    }
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, GpError> {
        Ok(self.values(x, grad)?.iter().map(NlmlValue::total).sum())
    }
}

/// Train a FITC sparse GP dynamics model with shared inducing inputs (see
/// the module doc): initial inducing inputs, full-GP hyperparameters on a
/// subset, then the joint FITC refinement. Returns the model and a report
/// whose per-output entries hold the FITC nlml and penalty at the result
/// (status, iterations and evaluations are the refinement's, shared by all
/// outputs, or the subset training's when there is no refinement).
pub fn train_sparse(
    inputs: Mat<f64>,
    targets: Mat<f64>,
    mean: MeanKind,
    opts: &SparseTrainOptions,
) -> Result<(SparseGpModel, TrainReport), GpError> {
    let t0 = Instant::now();
    validate_data(&inputs, &targets)?;
    let (n, d, e) = (inputs.nrows(), inputs.ncols(), targets.ncols());
    if opts.inducing == 0 {
        return Err(GpError::InvalidOptions(
            "inducing must be at least 1".into(),
        ));
    }
    if opts.hyper_subset < 2 {
        return Err(GpError::InvalidOptions(format!(
            "hyper_subset must be at least 2, got {}",
            opts.hyper_subset
        )));
    }
    let u0 = initial_inducing(&inputs, opts.inducing, opts.seed)?;
    let subset = uniform_subset(n, opts.hyper_subset, opts.seed);
    let xs = Mat::from_fn(subset.len(), d, |i, c| inputs[(subset[i], c)]);
    let ys = Mat::from_fn(subset.len(), e, |i, c| targets[(subset[i], c)]);
    let (sub_model, sub_report) = train_threads(xs, ys, mean, &opts.base, opts.threads)?;
    let p = theta_len(mean, d);
    let mut z: Vec<f64> = sub_model
        .hypers()
        .iter()
        .flat_map(|h| theta_from_hyper(h, mean))
        .collect();
    let m = u0.nrows();
    let u0t = row_major(u0.as_ref());
    if opts.optimise_inducing {
        z.extend_from_slice(&u0t);
    }
    let mut problems = Vec::with_capacity(e);
    let mut floors = Vec::with_capacity(e);
    for out in 0..e {
        let y = column(&targets, out);
        let mut pr = FitcProblem::new(&inputs, &y, mean, out, opts.base.penalty, opts.ridge)?;
        if let Some(scale) = opts.base.mean_prior_scale {
            pr = pr.with_mean_prior(&inputs, &y, scale)?;
        }
        // The full GP's noise floors, from the residual spread of its
        // initialisation on all the data.
        let theta0 = init_theta(&inputs, &y, mean, out)?;
        floors.push(log_noise_floor(&opts.base, theta0[d], out));
        problems.push(pr);
    }
    let mut obj = JointObjective {
        problems: &problems,
        p,
        m,
        d,
        optimise_inducing: opts.optimise_inducing,
        u_fixed: u0t.clone(),
        floors,
        threads: opts.threads.max(1),
        last: None,
    };
    let mut status = sub_report
        .outputs
        .first()
        .map_or(optim::Status::MaxIters, |o| o.status);
    let mut iterations = 0;
    let mut evals = 0;
    let mut failed_evals = 0;
    let mut initial_objective = None;
    if opts.line_searches > 0 {
        let oo = OptimOptions {
            method: Method::Lbfgs { memory: 20 },
            max_iters: opts.line_searches,
            max_evals: 4 * opts.line_searches + 10,
            grad_tol: opts.base.grad_tol,
            rel_decrease_tol: opts.base.rel_decrease_tol,
            ..OptimOptions::default()
        };
        oo.validate()
            .map_err(|err| GpError::InvalidOptions(err.to_string()))?;
        match optim::minimize(&mut obj, &z, &oo) {
            Ok(r) => {
                initial_objective = r.trace.first().map(|t| t.f);
                z = r.x;
                status = r.status;
                iterations = r.iterations;
                evals = r.evals;
                failed_evals = r.failed_evals;
            }
            // The starting point could not be evaluated: keep it only if
            // the model can be built (checked below), as with no refinement.
            Err(err) => {
                return Err(GpError::Training {
                    output: 0,
                    reason: format!("FITC refinement could not start: {err}"),
                })
            }
        }
    }
    // Clamp the noise and evaluate the parts at the result.
    for o in 0..e {
        clamp_noise(&mut z[o * p + d + 1], obj.floors[o]);
    }
    let mut g = vec![0.0; obj.dim()];
    let parts = obj.values(&z, &mut g)?;
    let mut hypers = Vec::with_capacity(e);
    let mut reports = Vec::with_capacity(e);
    let elapsed = t0.elapsed().as_secs_f64();
    for o in 0..e {
        hypers.push(hyper_from_theta(&z[o * p..(o + 1) * p], mean, o, d)?);
        let go = &g[o * p..(o + 1) * p];
        reports.push(OutputTrainReport {
            output: o,
            nlml: parts[o].nlml,
            penalty: parts[o].penalty,
            objective: parts[o].total(),
            initial_objective: if o == 0 { initial_objective } else { None },
            grad_norm: go.iter().fold(0.0, |a: f64, v| a.max(v.abs())),
            status,
            iterations,
            evals,
            failed_evals,
            starts: 1,
            best_start: 0,
            elapsed_secs: elapsed,
        });
    }
    let u = if opts.optimise_inducing {
        let ut = &z[e * p..];
        Mat::from_fn(m, d, |i, c| ut[i * d + c])
    } else {
        u0
    };
    let model = SparseGpModel::new(
        inputs,
        targets,
        mean,
        hypers,
        Inducing::Shared(u),
        opts.ridge,
    )?;
    Ok((
        model,
        TrainReport {
            outputs: reports,
            elapsed_secs: t0.elapsed().as_secs_f64(),
        },
    ))
}
