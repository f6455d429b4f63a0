//! Unconstrained minimisation of smooth functions with analytic gradients:
//! quasi-Newton directions and a strong-Wolfe line search.
//!
//! The user implements [`Objective`] (value and gradient in one call) and
//! [`minimize`] drives it. The algorithm is the one PILCO trains with
//! (Rasmussen's `minimize.m`), restated:
//!
//! * **Directions.** [`Method::Bfgs`] (the default) keeps a dense
//!   `n x n` inverse-Hessian approximation `H` and applies the BFGS update
//!   after every successful line search; [`Method::Lbfgs`] keeps the last `m`
//!   step/gradient-change pairs and applies `H` by the two-loop recursion.
//!   Dense BFGS is the default because the problems it serves are small:
//!   GP hyperparameters (`D + 2` to `2D + 3` parameters) and policies with a
//!   few hundred parameters. For `n = 300` the `O(n²)` update costs about
//!   `3·10⁵` flops, far below one evaluation of a PILCO objective, and the
//!   full matrix keeps all the curvature information that L-BFGS forgets:
//!   on GP training with n = 200, D = 18 (39 parameters, the hypCurb wall
//!   making the problem far from quadratic) dense BFGS converged in 220-315
//!   line searches where L-BFGS with m = 20 had not converged after 1000.
//!   `minimize.m` makes the same choice (BFGS below 1000 parameters, L-BFGS
//!   above). Before the
//!   first update `H` is rescaled to `(tᵀy / yᵀy) I` (Nocedal and Wright,
//!   eq. 6.20), so the unit quasi-Newton step is well scaled from the second
//!   iteration on.
//! * **Line search.** Bracketing by cubic extrapolation, then sectioning by
//!   cubic interpolation, until the strong Wolfe conditions
//!   `f(a) ≤ f(0) + ρ a f'(0)` and `|f'(a)| ≤ σ |f'(0)|` hold, with at most
//!   [`LineSearchParams::max_evals`] evaluations. Extrapolated steps are at
//!   least `1 + INT` and at most `EXT` times the previous bracket width,
//!   interpolated steps at least `INT` of the bracket away from its ends.
//!   Defaults: `σ = 0.5`, `ρ = 0.05`, `INT = 0.1`, `EXT = 3`, 10 evaluations
//!   (`minimize.m` uses `σ = 0.5` for BFGS, `ρ = 0`, `EXT = 5`).
//! * **Failed evaluations.** An evaluation that returns an error, a
//!   non-finite value or a non-finite gradient entry does not abort: the
//!   trial step is halved toward the last good point of the bracket and the
//!   evaluation retried, within the line search's evaluation limit. A line
//!   search that ends without satisfying the Wolfe conditions still moves to
//!   the best point it found (never worse than its start), discards the
//!   curvature memory and tries steepest descent; a second consecutive
//!   failure ends the run. The result is always the best point seen.
//! * **Budgets and tests.** [`OptimOptions::max_evals`] counts every call of
//!   [`Objective::eval`], failed or not, including the first;
//!   [`OptimOptions::max_iters`] counts line searches. Neither is ever
//!   exceeded. Convergence is declared when `‖∇f‖_∞ ≤ grad_tol`, or after a
//!   successful line search with
//!   `f_prev - f ≤ rel_decrease_tol · max(|f_prev|, |f|, 1)`.
//!
//! All work vectors (and `H`) are allocated once per [`minimize`] call; an
//! iteration allocates nothing except the amortised growth of the trace.

use std::fmt;
use std::time::Instant;

use serde::{Deserialize, Serialize};

/// A smooth function `f: Rⁿ → R` with its gradient.
pub trait Objective {
    /// The error an evaluation can fail with (it does not abort [`minimize`]).
    type Error;
    /// Number of parameters `n`.
    fn dim(&self) -> usize;
    /// Return `f(x)` and write `∇f(x)` into `grad` (length `n`).
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, Self::Error>;
}

impl<O: Objective + ?Sized> Objective for &mut O {
    type Error = O::Error;
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, Self::Error> {
        (**self).eval(x, grad)
    }
}

/// An [`Objective`] made from a closure `(x, grad) -> Result<f, E>`.
pub struct FnObjective<F> {
    dim: usize,
    f: F,
}

impl<F> FnObjective<F> {
    /// Wrap `f` as an objective of `dim` parameters.
    pub fn new(dim: usize, f: F) -> Self {
        Self { dim, f }
    }
}

impl<F> fmt::Debug for FnObjective<F> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FnObjective")
            .field("dim", &self.dim)
            .finish_non_exhaustive()
    }
}

impl<F, E> Objective for FnObjective<F>
where
    F: FnMut(&[f64], &mut [f64]) -> Result<f64, E>,
{
    type Error = E;
    fn dim(&self) -> usize {
        self.dim
    }
    fn eval(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64, E> {
        (self.f)(x, grad)
    }
}

/// How search directions are built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Method {
    /// Dense BFGS inverse-Hessian update (`n²` memory, `O(n²)` per iteration).
    Bfgs,
    /// Limited-memory BFGS keeping the last `memory` pairs (`2·memory·n`
    /// memory, `O(memory·n)` per iteration).
    Lbfgs {
        /// Number of stored pairs (at least 1).
        memory: usize,
    },
}

/// Parameters of the strong-Wolfe line search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LineSearchParams {
    /// Curvature condition `|f'(a)| ≤ sig |f'(0)|` (`minimize.m`'s SIG).
    pub sig: f64,
    /// Sufficient decrease `f(a) ≤ f(0) + rho a f'(0)` (RHO), `0 ≤ rho < sig`.
    pub rho: f64,
    /// Keep interpolated points this fraction of the bracket away from its
    /// ends, and extrapolate by at least `1 + int` (INT), `0 < int < 0.5`.
    pub int: f64,
    /// Extrapolate by at most this factor of the current bracket (EXT), `> 1`.
    pub ext: f64,
    /// Evaluations allowed per line search, back-offs included (MFEPLS).
    pub max_evals: usize,
}

impl Default for LineSearchParams {
    fn default() -> Self {
        Self {
            sig: 0.5,
            rho: 0.05,
            int: 0.1,
            ext: 3.0,
            max_evals: 10,
        }
    }
}

/// Options of [`minimize`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OptimOptions {
    /// Direction method.
    pub method: Method,
    /// Maximum number of line searches (iterations).
    pub max_iters: usize,
    /// Maximum number of objective evaluations, the initial one included.
    pub max_evals: usize,
    /// Stop when `‖∇f‖_∞ ≤ grad_tol`.
    pub grad_tol: f64,
    /// Stop after a successful line search that decreased `f` by at most
    /// `rel_decrease_tol · max(|f_prev|, |f|, 1)` (0 disables the test).
    pub rel_decrease_tol: f64,
    /// The first trial step of a line search is at most this long in
    /// parameter space (`minimize.m` uses 1); extrapolation may go further.
    pub max_step: f64,
    /// Line search parameters.
    pub line_search: LineSearchParams,
}

impl Default for OptimOptions {
    fn default() -> Self {
        Self {
            method: Method::Bfgs,
            max_iters: 500,
            max_evals: 5000,
            grad_tol: 1e-8,
            rel_decrease_tol: 1e-12,
            max_step: 1.0,
            line_search: LineSearchParams::default(),
        }
    }
}

impl OptimOptions {
    /// Check the options; [`minimize`] calls this first.
    pub fn validate(&self) -> Result<(), OptionsError> {
        let ls = &self.line_search;
        let bad = |what: &str| Err(OptionsError(what.to_string()));
        if !(ls.sig > 0.0 && ls.sig < 1.0) {
            return bad("line_search.sig must be in (0, 1)");
        }
        if !(ls.rho >= 0.0 && ls.rho < ls.sig) {
            return bad("line_search.rho must be in [0, sig)");
        }
        if !(ls.int > 0.0 && ls.int < 0.5) {
            return bad("line_search.int must be in (0, 0.5)");
        }
        if !(ls.ext > 1.0 && ls.ext.is_finite()) {
            return bad("line_search.ext must be finite and > 1");
        }
        if ls.max_evals == 0 {
            return bad("line_search.max_evals must be at least 1");
        }
        if self.max_evals == 0 {
            return bad("max_evals must be at least 1 (the initial evaluation)");
        }
        if self.grad_tol.is_nan() || self.grad_tol < 0.0 {
            return bad("grad_tol must be >= 0");
        }
        if self.rel_decrease_tol.is_nan() || self.rel_decrease_tol < 0.0 {
            return bad("rel_decrease_tol must be >= 0");
        }
        if self.max_step.is_nan() || self.max_step <= 0.0 {
            return bad("max_step must be > 0 (it may be infinite)");
        }
        if let Method::Lbfgs { memory: 0 } = self.method {
            return bad("L-BFGS memory must be at least 1");
        }
        Ok(())
    }
}

/// Invalid [`OptimOptions`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid optimiser options: {0}")]
pub struct OptionsError(pub String);

/// Why one evaluation was rejected.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum EvalFailure<E> {
    /// The objective returned an error.
    Objective(E),
    /// The value was NaN or infinite.
    NonFiniteValue(f64),
    /// A gradient entry was NaN or infinite.
    NonFiniteGradient {
        /// Index of the first offending entry.
        index: usize,
    },
}

impl<E: fmt::Display> fmt::Display for EvalFailure<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EvalFailure::Objective(e) => write!(f, "objective failed: {e}"),
            EvalFailure::NonFiniteValue(v) => write!(f, "objective value is {v}"),
            EvalFailure::NonFiniteGradient { index } => {
                write!(f, "gradient entry {index} is not finite")
            }
        }
    }
}

/// Errors that prevent [`minimize`] from starting.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum OptimError<E: fmt::Debug + fmt::Display> {
    /// The starting point's length differs from [`Objective::dim`].
    #[error("starting point has {got} entries, the objective has {expected} parameters")]
    Dimension {
        /// `Objective::dim()`.
        expected: usize,
        /// Length of `x0`.
        got: usize,
    },
    /// The options are invalid.
    #[error(transparent)]
    Options(#[from] OptionsError),
    /// The objective could not be evaluated at the starting point, so there
    /// is no good point to back off to.
    #[error("evaluation at the starting point failed: {0}")]
    InitialEvaluation(EvalFailure<E>),
}

/// Which convergence test fired.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Convergence {
    /// `‖∇f‖_∞ ≤ grad_tol`.
    GradientNorm,
    /// The last successful line search decreased `f` by at most
    /// `rel_decrease_tol · max(|f_prev|, |f|, 1)`.
    RelativeDecrease,
}

/// Why [`minimize`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Status {
    /// A convergence test was met.
    Converged(Convergence),
    /// The evaluation budget is spent.
    MaxEvals,
    /// The line-search budget is spent.
    MaxIters,
    /// Two consecutive line searches (the second along steepest descent)
    /// could not satisfy the Wolfe conditions.
    LineSearchFailed,
    /// As [`Status::LineSearchFailed`], and the last line search ended on an
    /// evaluation failure that halving the step did not cure.
    EvaluationFailed,
}

impl Status {
    /// Whether a convergence test was met.
    pub fn is_converged(&self) -> bool {
        matches!(self, Status::Converged(_))
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Status::Converged(Convergence::GradientNorm) => "converged (gradient norm)",
            Status::Converged(Convergence::RelativeDecrease) => "converged (relative decrease)",
            Status::MaxEvals => "evaluation budget spent",
            Status::MaxIters => "line-search budget spent",
            Status::LineSearchFailed => "line search failed",
            Status::EvaluationFailed => "objective evaluations kept failing",
        })
    }
}

/// Progress after the initial evaluation (iteration 0) and after every line
/// search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceEntry {
    /// Line searches done.
    pub iteration: usize,
    /// Objective value at the current point.
    pub f: f64,
    /// `‖∇f‖_∞` at the current point.
    pub grad_norm: f64,
    /// Evaluations done (failed ones included).
    pub evals: usize,
    /// Wall time since [`minimize`] started.
    pub elapsed_secs: f64,
}

/// The outcome of [`minimize`].
#[derive(Debug, Clone)]
pub struct OptimResult<E> {
    /// Best point found.
    pub x: Vec<f64>,
    /// Objective value at `x`.
    pub f: f64,
    /// Gradient at `x`.
    pub grad: Vec<f64>,
    /// Why the run stopped.
    pub status: Status,
    /// Line searches done.
    pub iterations: usize,
    /// Evaluations done (failed ones included).
    pub evals: usize,
    /// Evaluations that failed and were backed off.
    pub failed_evals: usize,
    /// The most recent evaluation failure, if any.
    pub last_failure: Option<EvalFailure<E>>,
    /// Progress, one entry for the start and one per line search.
    pub trace: Vec<TraceEntry>,
    /// Wall time of the run.
    pub elapsed_secs: f64,
}

/// Minimise `obj` from `x0`.
///
/// Returns an error only when nothing can be done: a wrong starting
/// dimension, invalid options, or a failed evaluation at `x0`. Every other
/// outcome, including budgets running out and repeated evaluation failures,
/// is an [`OptimResult`] holding the best point and a [`Status`].
pub fn minimize<O>(
    obj: &mut O,
    x0: &[f64],
    opts: &OptimOptions,
) -> Result<OptimResult<O::Error>, OptimError<O::Error>>
where
    O: Objective + ?Sized,
    O::Error: fmt::Debug + fmt::Display,
{
    opts.validate()?;
    let n = obj.dim();
    if x0.len() != n {
        return Err(OptimError::Dimension {
            expected: n,
            got: x0.len(),
        });
    }
    let start = Instant::now();
    let mut x = x0.to_vec();
    let mut g = vec![0.0; n];
    let mut f = match checked_eval(obj, &x, &mut g) {
        Ok(f) => f,
        Err(e) => return Err(OptimError::InitialEvaluation(e)),
    };
    let mut evals = 1usize;
    let mut failed_evals = 0usize;
    let mut last_failure = None;
    let mut trace = Vec::with_capacity(opts.max_iters.min(4096) + 1);
    trace.push(TraceEntry {
        iteration: 0,
        f,
        grad_norm: norm_inf(&g),
        evals,
        elapsed_secs: start.elapsed().as_secs_f64(),
    });

    let mut dir = Directions::new(opts.method, n);
    let mut d = vec![0.0; n];
    let mut t = vec![0.0; n];
    let mut y = vec![0.0; n];
    let mut ls = LineSearch::new(n);

    let mut iterations = 0usize;
    let mut last_ok = true;
    let status = loop {
        if norm_inf(&g) <= opts.grad_tol {
            break Status::Converged(Convergence::GradientNorm);
        }
        if iterations >= opts.max_iters {
            break Status::MaxIters;
        }
        if evals >= opts.max_evals {
            break Status::MaxEvals;
        }

        // Direction and first trial step.
        let mut steepest = dir.is_empty();
        dir.direction(&g, &mut d);
        let mut s0 = dot(&g, &d);
        if !(s0 < 0.0 && s0.is_finite()) {
            dir.reset();
            steepest = true;
            dir.direction(&g, &mut d);
            s0 = dot(&g, &d);
        }
        let dnorm = norm2(&d);
        let a0 = if dir.has_curvature() {
            1.0
        } else {
            // No curvature yet: a steepest-descent step of length
            // |g| / (1 + |g|) < 1. (minimize.m's first step a = 1/(1 + |g|²) has
            // length |g| / (1 + |g|²), which vanishes for large gradients.)
            1.0 / (1.0 + dnorm)
        };
        let a0 = a0.min(opts.max_step / dnorm);

        let limit = opts.line_search.max_evals.min(opts.max_evals - evals);
        let line = Line {
            x0: &x,
            d: &d,
            f0: f,
            s0,
        };
        let out = ls.run(obj, line, a0, limit, &opts.line_search, &mut last_failure);
        evals += out.evals;
        failed_evals += out.failed;
        iterations += 1;

        let f_prev = f;
        if out.a > 0.0 {
            for i in 0..n {
                t[i] = out.a * d[i];
                x[i] += t[i];
            }
            let gnew = ls.grad_mut(out.slot);
            for i in 0..n {
                y[i] = gnew[i] - g[i];
            }
            std::mem::swap(&mut g, ls.grad_vec_mut(out.slot));
            f = out.f;
        }
        if out.satisfied {
            dir.update(&t, &y);
        }
        trace.push(TraceEntry {
            iteration: iterations,
            f,
            grad_norm: norm_inf(&g),
            evals,
            elapsed_secs: start.elapsed().as_secs_f64(),
        });

        if norm_inf(&g) <= opts.grad_tol {
            break Status::Converged(Convergence::GradientNorm);
        }
        if !out.satisfied {
            if evals >= opts.max_evals {
                break Status::MaxEvals;
            }
            // A second failure in a row, or a steepest-descent search that
            // could not move at all (retrying it would repeat it exactly).
            if !last_ok || (steepest && out.a == 0.0) {
                break if out.ended_on_failure {
                    Status::EvaluationFailed
                } else {
                    Status::LineSearchFailed
                };
            }
            last_ok = false;
            dir.reset();
            continue;
        }
        last_ok = true;
        if opts.rel_decrease_tol > 0.0 {
            let scale = f_prev.abs().max(f.abs()).max(1.0);
            if f_prev - f <= opts.rel_decrease_tol * scale {
                break Status::Converged(Convergence::RelativeDecrease);
            }
        }
    };

    Ok(OptimResult {
        x,
        f,
        grad: g,
        status,
        iterations,
        evals,
        failed_evals,
        last_failure,
        trace,
        elapsed_secs: start.elapsed().as_secs_f64(),
    })
}

/// Evaluate and reject non-finite values and gradients.
fn checked_eval<O: Objective + ?Sized>(
    obj: &mut O,
    x: &[f64],
    g: &mut [f64],
) -> Result<f64, EvalFailure<O::Error>> {
    let f = obj.eval(x, g).map_err(EvalFailure::Objective)?;
    if !f.is_finite() {
        return Err(EvalFailure::NonFiniteValue(f));
    }
    if let Some(index) = g.iter().position(|v| !v.is_finite()) {
        return Err(EvalFailure::NonFiniteGradient { index });
    }
    Ok(f)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm2(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

fn norm_inf(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Quasi-Newton direction state.
#[derive(Debug)]
enum Directions {
    Dense {
        n: usize,
        /// Row-major inverse-Hessian approximation; valid when `updated`.
        h: Vec<f64>,
        hy: Vec<f64>,
        updated: bool,
        /// `tᵀy / yᵀy` of the last update, used to scale steepest descent
        /// after a reset.
        gamma: Option<f64>,
    },
    Limited {
        n: usize,
        m: usize,
        /// Pair `k` at `s[k*n..]`, `y[k*n..]`, ring buffer of `m`.
        s: Vec<f64>,
        y: Vec<f64>,
        rho: Vec<f64>,
        alpha: Vec<f64>,
        /// Pairs stored (≤ m) and the index of the next write.
        len: usize,
        next: usize,
        gamma: Option<f64>,
    },
}

impl Directions {
    fn new(method: Method, n: usize) -> Self {
        match method {
            Method::Bfgs => Directions::Dense {
                n,
                h: vec![0.0; n * n],
                hy: vec![0.0; n],
                updated: false,
                gamma: None,
            },
            Method::Lbfgs { memory } => Directions::Limited {
                n,
                m: memory,
                s: vec![0.0; memory * n],
                y: vec![0.0; memory * n],
                rho: vec![0.0; memory],
                alpha: vec![0.0; memory],
                len: 0,
                next: 0,
                gamma: None,
            },
        }
    }

    /// No curvature pairs: the next direction is (scaled) steepest descent.
    fn is_empty(&self) -> bool {
        match self {
            Directions::Dense { updated, .. } => !updated,
            Directions::Limited { len, .. } => *len == 0,
        }
    }

    /// Whether the direction carries a curvature scale (so a unit step is
    /// meaningful).
    fn has_curvature(&self) -> bool {
        match self {
            Directions::Dense { gamma, .. } | Directions::Limited { gamma, .. } => gamma.is_some(),
        }
    }

    fn reset(&mut self) {
        match self {
            Directions::Dense { updated, .. } => *updated = false,
            Directions::Limited { len, next, .. } => {
                *len = 0;
                *next = 0;
            }
        }
    }

    /// `d = -H g`.
    fn direction(&mut self, g: &[f64], d: &mut [f64]) {
        match self {
            Directions::Dense {
                n,
                h,
                updated,
                gamma,
                ..
            } => {
                if *updated {
                    for i in 0..*n {
                        let row = &h[i * *n..(i + 1) * *n];
                        d[i] = -dot(row, g);
                    }
                } else {
                    let scale = gamma.unwrap_or(1.0);
                    for i in 0..*n {
                        d[i] = -scale * g[i];
                    }
                }
            }
            Directions::Limited {
                n,
                m,
                s,
                y,
                rho,
                alpha,
                len,
                next,
                gamma,
            } => {
                let n = *n;
                d.copy_from_slice(g);
                // Newest to oldest.
                for k in 0..*len {
                    let j = (*next + *m - 1 - k) % *m;
                    let sj = &s[j * n..(j + 1) * n];
                    let yj = &y[j * n..(j + 1) * n];
                    let a = rho[j] * dot(sj, d);
                    alpha[j] = a;
                    for i in 0..n {
                        d[i] -= a * yj[i];
                    }
                }
                let scale = gamma.unwrap_or(1.0);
                for v in d.iter_mut() {
                    *v *= scale;
                }
                // Oldest to newest.
                for k in (0..*len).rev() {
                    let j = (*next + *m - 1 - k) % *m;
                    let sj = &s[j * n..(j + 1) * n];
                    let yj = &y[j * n..(j + 1) * n];
                    let b = rho[j] * dot(yj, d);
                    let c = alpha[j] - b;
                    for i in 0..n {
                        d[i] += c * sj[i];
                    }
                }
                for v in d.iter_mut() {
                    *v = -*v;
                }
            }
        }
    }

    /// Add the pair `t = x_new - x`, `y = g_new - g` (skipped unless `tᵀy > 0`).
    fn update(&mut self, t: &[f64], yv: &[f64]) {
        let ty = dot(t, yv);
        let yy = dot(yv, yv);
        if !(ty > 0.0 && yy > 0.0 && ty.is_finite() && yy.is_finite()) {
            return;
        }
        match self {
            Directions::Dense {
                n,
                h,
                hy,
                updated,
                gamma,
            } => {
                let n = *n;
                *gamma = Some(ty / yy);
                if !*updated {
                    // H = (tᵀy / yᵀy) I before the first update.
                    let g0 = ty / yy;
                    h.iter_mut().for_each(|v| *v = 0.0);
                    for i in 0..n {
                        h[i * n + i] = g0;
                    }
                    *updated = true;
                }
                for i in 0..n {
                    hy[i] = dot(&h[i * n..(i + 1) * n], yv);
                }
                let yhy = dot(yv, hy);
                let c = (ty + yhy) / (ty * ty);
                for i in 0..n {
                    let row = &mut h[i * n..(i + 1) * n];
                    let (ti, hyi) = (t[i], hy[i]);
                    for j in 0..n {
                        row[j] += c * ti * t[j] - (hyi * t[j] + ti * hy[j]) / ty;
                    }
                }
            }
            Directions::Limited {
                n,
                m,
                s,
                y,
                rho,
                len,
                next,
                gamma,
                ..
            } => {
                let n = *n;
                let j = *next;
                s[j * n..(j + 1) * n].copy_from_slice(t);
                y[j * n..(j + 1) * n].copy_from_slice(yv);
                rho[j] = 1.0 / ty;
                *next = (j + 1) % *m;
                *len = (*len + 1).min(*m);
                *gamma = Some(ty / yy);
            }
        }
    }
}

/// A point on the search line: step `a`, value, directional derivative and
/// the pool slot holding its gradient (`ORIGIN` for the line's start, whose
/// gradient is the caller's).
#[derive(Debug, Clone, Copy)]
struct Pt {
    a: f64,
    f: f64,
    s: f64,
    slot: usize,
}

const ORIGIN: usize = usize::MAX;
const POOL: usize = 4;

/// Where a trial point stands with respect to the strong Wolfe conditions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wolfe {
    /// Sufficient decrease fails.
    TooHigh,
    /// Decrease ok, slope still below `-sig |s0|`: extrapolate.
    Steep,
    /// Decrease ok, slope above `sig |s0|`: overshot a minimum.
    Rising,
    /// Both conditions hold.
    Satisfied,
}

#[derive(Debug, Clone, Copy)]
struct Conditions {
    f0: f64,
    s0: f64,
    rho: f64,
    sig: f64,
}

impl Conditions {
    fn check(&self, p: &Pt) -> Wolfe {
        if p.f > self.f0 + self.rho * p.a * self.s0 {
            Wolfe::TooHigh
        } else if p.s < self.sig * self.s0 {
            Wolfe::Steep
        } else if p.s > -self.sig * self.s0 {
            Wolfe::Rising
        } else {
            Wolfe::Satisfied
        }
    }
}

/// Outcome of one line search.
#[derive(Debug, Clone, Copy)]
struct LsOutcome {
    /// Accepted step (0 when no point better than the start was found).
    a: f64,
    f: f64,
    slot: usize,
    satisfied: bool,
    evals: usize,
    failed: usize,
    ended_on_failure: bool,
}

/// The line a search runs along: `x0 + a d`, with value `f0` and slope
/// `s0 = gᵀ d < 0` at `a = 0`.
#[derive(Debug, Clone, Copy)]
struct Line<'a> {
    x0: &'a [f64],
    d: &'a [f64],
    f0: f64,
    s0: f64,
}

/// The evaluations of one line search: `used` of at most `limit`, `failed`
/// of them failed, the last failure kept for the caller.
#[derive(Debug)]
struct Budget<'f, E> {
    used: usize,
    failed: usize,
    limit: usize,
    last_failure: &'f mut Option<EvalFailure<E>>,
}

impl<E> Budget<'_, E> {
    fn exhausted(&self) -> bool {
        self.used >= self.limit
    }
}

/// Line-search work space: the trial point and a pool of gradients.
#[derive(Debug)]
struct LineSearch {
    xt: Vec<f64>,
    pool: [Vec<f64>; POOL],
}

impl LineSearch {
    fn new(n: usize) -> Self {
        Self {
            xt: vec![0.0; n],
            pool: std::array::from_fn(|_| vec![0.0; n]),
        }
    }

    fn grad_mut(&mut self, slot: usize) -> &mut [f64] {
        &mut self.pool[slot]
    }

    fn grad_vec_mut(&mut self, slot: usize) -> &mut Vec<f64> {
        &mut self.pool[slot]
    }

    fn free_slot(busy: [usize; 3]) -> usize {
        (0..POOL).find(|s| !busy.contains(s)).unwrap_or(0)
    }

    /// Evaluate on `line` at step `p.a` into `p.slot`, halving the step
    /// toward `toward` on failure, within the budget (which counts every
    /// evaluation and failure). Returns whether `p` now holds a good
    /// evaluation.
    fn eval_with_backoff<O>(
        &mut self,
        obj: &mut O,
        line: &Line<'_>,
        p: &mut Pt,
        toward: f64,
        budget: &mut Budget<'_, O::Error>,
    ) -> bool
    where
        O: Objective + ?Sized,
    {
        let (x0, d) = (line.x0, line.d);
        while !budget.exhausted() {
            budget.used += 1;
            for i in 0..x0.len() {
                self.xt[i] = x0[i] + p.a * d[i];
            }
            let g = &mut self.pool[p.slot];
            match checked_eval(obj, &self.xt, g) {
                Ok(f) => {
                    p.f = f;
                    p.s = dot(g, d);
                    if p.s.is_finite() {
                        return true;
                    }
                    budget.failed += 1;
                    *budget.last_failure = Some(EvalFailure::NonFiniteGradient { index: 0 });
                }
                Err(e) => {
                    budget.failed += 1;
                    *budget.last_failure = Some(e);
                }
            }
            p.a = 0.5 * (toward + p.a);
        }
        false
    }

    /// One line search along `line`, first trial step `a0`, at most
    /// `limit ≥ 1` evaluations; the last failed evaluation, if any, goes to
    /// `last_failure`.
    fn run<O>(
        &mut self,
        obj: &mut O,
        line: Line<'_>,
        a0: f64,
        limit: usize,
        prm: &LineSearchParams,
        last_failure: &mut Option<EvalFailure<O::Error>>,
    ) -> LsOutcome
    where
        O: Objective + ?Sized,
    {
        let cond = Conditions {
            f0: line.f0,
            s0: line.s0,
            rho: prm.rho,
            sig: prm.sig,
        };
        let origin = Pt {
            a: 0.0,
            f: line.f0,
            s: line.s0,
            slot: ORIGIN,
        };
        let mut budget = Budget {
            used: 0,
            failed: 0,
            limit,
            last_failure,
        };
        let mut p0 = origin;
        let mut p1 = origin;
        let mut p3 = Pt {
            a: a0,
            f: f64::NAN,
            s: f64::NAN,
            slot: Self::free_slot([p0.slot, p1.slot, ORIGIN]),
        };

        // Extrapolate while the slope stays steeply negative.
        let mut p3_ok;
        loop {
            p3_ok = self.eval_with_backoff(obj, &line, &mut p3, p1.a, &mut budget);
            if !p3_ok || cond.check(&p3) != Wolfe::Steep || budget.exhausted() {
                break;
            }
            p0 = p1;
            p1 = p3;
            let a = p0.a + min_cubic(p1.a - p0.a, p1.f - p0.f, p0.s, p1.s, true, prm);
            p3 = Pt {
                a,
                f: f64::NAN,
                s: f64::NAN,
                slot: Self::free_slot([p0.slot, p1.slot, ORIGIN]),
            };
        }

        // Section the bracket [p1, p3] by cubic interpolation.
        let mut ended_on_failure = false;
        let p2 = if !p3_ok {
            ended_on_failure = true;
            p1
        } else {
            loop {
                let best = if p1.f > p3.f { p3 } else { p1 };
                if cond.check(&best) == Wolfe::Satisfied || budget.exhausted() {
                    break best;
                }
                let a = p1.a + min_cubic(p3.a - p1.a, p3.f - p1.f, p1.s, p3.s, false, prm);
                let mut p2 = Pt {
                    a,
                    f: f64::NAN,
                    s: f64::NAN,
                    slot: Self::free_slot([p1.slot, p3.slot, ORIGIN]),
                };
                let ok = self.eval_with_backoff(obj, &line, &mut p2, p1.a, &mut budget);
                if !ok {
                    ended_on_failure = true;
                    break if p1.f > p3.f { p3 } else { p1 };
                }
                let w = cond.check(&p2);
                if w == Wolfe::TooHigh || (w != Wolfe::Steep && p2.s > 0.0) {
                    p3 = p2;
                } else {
                    p1 = p2;
                }
            }
        };
        let satisfied = cond.check(&p2) == Wolfe::Satisfied && p2.slot != ORIGIN;
        LsOutcome {
            a: if p2.slot == ORIGIN { 0.0 } else { p2.a },
            f: p2.f,
            slot: p2.slot,
            satisfied,
            evals: budget.used,
            failed: budget.failed,
            ended_on_failure: ended_on_failure && !satisfied,
        }
    }
}

/// Minimiser of the cubic through `(0, 0)` with slope `s0` and `(x, df)`
/// with slope `s1`, safeguarded: when extrapolating the result lies in
/// `[(1 + INT) x, EXT x]`, when interpolating in `[INT x, (1 - INT) x]`.
fn min_cubic(x: f64, df: f64, s0: f64, s1: f64, extrapolate: bool, prm: &LineSearchParams) -> f64 {
    let a = -6.0 * df + 3.0 * (s0 + s1) * x;
    let b = 3.0 * df - (2.0 * s0 + s1) * x;
    let disc = b * b - a * s0 * x;
    let mut z = if disc >= 0.0 {
        -s0 * x * x / (b + disc.sqrt())
    } else {
        f64::NAN
    };
    if extrapolate {
        if !z.is_finite() || z < x || z > x * prm.ext {
            z = prm.ext * x;
        }
        z.max((1.0 + prm.int) * x)
    } else {
        if !z.is_finite() || z < 0.0 || z > x {
            z = 0.5 * x;
        }
        z.clamp(prm.int * x, (1.0 - prm.int) * x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::convert::Infallible;

    /// Chained Rosenbrock `Σ 100 (x_{i+1} - x_i²)² + (1 - x_i)²`, minimum 0 at 1.
    fn rosenbrock(x: &[f64], g: &mut [f64]) -> f64 {
        let n = x.len();
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut f = 0.0;
        for i in 0..n - 1 {
            let a = x[i + 1] - x[i] * x[i];
            let b = 1.0 - x[i];
            f += 100.0 * a * a + b * b;
            g[i] += -400.0 * a * x[i] - 2.0 * b;
            g[i + 1] += 200.0 * a;
        }
        f
    }

    fn rosen_obj(n: usize) -> impl Objective<Error = Infallible> {
        FnObjective::new(n, |x: &[f64], g: &mut [f64]| Ok(rosenbrock(x, g)))
    }

    fn tight() -> OptimOptions {
        OptimOptions {
            max_iters: 2000,
            max_evals: 20000,
            // Near the minimum the Hessian's smallest eigenvalue is about 0.4
            // (2-D) and ~0.01 at worst (10-D chained), so |x - 1| ≲ |g| / λ_min;
            // 1e-11 keeps that below 1e-8 with a margin of 10.
            grad_tol: 1e-11,
            rel_decrease_tol: 0.0,
            ..OptimOptions::default()
        }
    }

    fn max_dev_from_one(x: &[f64]) -> f64 {
        x.iter().fold(0.0, |m, v| m.max((v - 1.0).abs()))
    }

    #[test]
    fn rosenbrock_2d_bfgs_and_lbfgs_converge() {
        for method in [Method::Bfgs, Method::Lbfgs { memory: 5 }] {
            let mut obj = rosen_obj(2);
            let opts = OptimOptions { method, ..tight() };
            let r = minimize(&mut obj, &[-1.2, 1.0], &opts).unwrap();
            eprintln!(
                "2-D {method:?}: {:?} after {} line searches, {} evals, x = {:?}",
                r.status, r.iterations, r.evals, r.x
            );
            assert!(r.status.is_converged(), "{:?}", r.status);
            assert!(max_dev_from_one(&r.x) <= 1e-8, "{:?}", r.x);
        }
    }

    #[test]
    fn rosenbrock_10d_bfgs_and_lbfgs_converge() {
        let x0: Vec<f64> = (0..10)
            .map(|i| if i % 2 == 0 { -1.2 } else { 1.0 })
            .collect();
        for method in [Method::Bfgs, Method::Lbfgs { memory: 10 }] {
            let mut obj = rosen_obj(10);
            let opts = OptimOptions { method, ..tight() };
            let r = minimize(&mut obj, &x0, &opts).unwrap();
            eprintln!(
                "10-D {method:?}: {:?} after {} line searches, {} evals, f = {:e}",
                r.status, r.iterations, r.evals, r.f
            );
            assert!(r.status.is_converged(), "{:?}", r.status);
            assert!(max_dev_from_one(&r.x) <= 1e-8, "{:?}", r.x);
        }
    }

    #[test]
    fn quadratic_terminates_in_n_plus_one_line_searches() {
        // f = ½ xᵀA x - bᵀx with A = B Bᵀ + I (n = 8, condition number ~ 50).
        let n = 8;
        let bm: Vec<f64> = (0..n * n)
            .map(|k| (((k * 37 + 11) % 17) as f64 - 8.0) / 8.0)
            .collect();
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = (0..n).map(|k| bm[i * n + k] * bm[j * n + k]).sum::<f64>()
                    + if i == j { 1.0 } else { 0.0 };
            }
        }
        let b: Vec<f64> = (0..n).map(|i| (i as f64 - 3.5) * 0.7).collect();
        let a2 = a.clone();
        let b2 = b.clone();
        let mut obj = FnObjective::new(n, move |x: &[f64], g: &mut [f64]| {
            let mut f = 0.0;
            for i in 0..n {
                let ax: f64 = (0..n).map(|j| a2[i * n + j] * x[j]).sum();
                g[i] = ax - b2[i];
                f += 0.5 * x[i] * ax - b2[i] * x[i];
            }
            Ok::<f64, Infallible>(f)
        });
        // Exact-ish line search: |f'(a)| ≤ 1e-6 |f'(0)| (ρ = 0 as in
        // minimize.m). On a quadratic the cubic fit is exact, so this costs
        // one or two extra evaluations; σ much smaller than 1e-6 asks for
        // slopes below the rounding error of the gradient near the end.
        // The gradient test, 1e-9 of the initial ‖g‖∞ = 18.3, is met only if
        // the n conjugate steps really solved the system.
        let opts = OptimOptions {
            max_step: f64::INFINITY,
            grad_tol: 2e-8,
            rel_decrease_tol: 0.0,
            line_search: LineSearchParams {
                sig: 1e-6,
                rho: 0.0,
                ..LineSearchParams::default()
            },
            ..OptimOptions::default()
        };
        let x0 = vec![3.0; n];
        let r = minimize(&mut obj, &x0, &opts).unwrap();
        eprintln!(
            "quadratic: {:?} after {} line searches",
            r.status, r.iterations
        );
        for t in &r.trace {
            eprintln!("  {t:?}");
        }
        assert_eq!(r.status, Status::Converged(Convergence::GradientNorm));
        assert!(r.iterations <= n + 1, "{} line searches", r.iterations);
        // The residual of A x = b is the gradient; check it directly too
        // (λ_min(A) ≥ 1, so also |x - x*| ≤ 2e-8 · √n).
        for i in 0..n {
            let ax: f64 = (0..n).map(|j| a[i * n + j] * r.x[j]).sum();
            assert!((ax - b[i]).abs() <= 2e-8);
        }
    }

    #[test]
    fn nan_and_error_regions_are_backed_off() {
        // Rosenbrock that is an error above x_1 = 1.2 and NaN in a band below
        // the valley for x_0 > 0 (x_1 < x_0² - 0.05). From (-1.2, 1) the first
        // trial step (-0.28, 1.38) and later overshoots across the valley land
        // there; the minimum (1, 1) and the valley floor are in the good region.
        let mut nan_hits = 0usize;
        let mut err_hits = 0usize;
        let r = {
            let mut obj = FnObjective::new(2, |x: &[f64], g: &mut [f64]| {
                if x[1] > 1.2 {
                    err_hits += 1;
                    return Err("outside the domain");
                }
                let f = rosenbrock(x, g);
                if x[0] > 0.0 && x[1] < x[0] * x[0] - 0.05 {
                    nan_hits += 1;
                    return Ok(f64::NAN);
                }
                Ok(f)
            });
            minimize(&mut obj, &[-1.2, 1.0], &tight()).unwrap()
        };
        eprintln!(
            "NaN test: {:?}, {} evals ({} failed: {nan_hits} NaN, {err_hits} errors), x = {:?}",
            r.status, r.evals, r.failed_evals, r.x
        );
        assert!(
            nan_hits > 0 && err_hits > 0,
            "a failure region was never visited"
        );
        assert_eq!(r.failed_evals, nan_hits + err_hits);
        assert!(r.status.is_converged(), "{:?}", r.status);
        assert!(max_dev_from_one(&r.x) <= 1e-8, "{:?}", r.x);
    }

    #[test]
    fn evaluation_failures_everywhere_but_the_start_end_the_run() {
        let mut calls = 0usize;
        let mut obj = FnObjective::new(2, |x: &[f64], g: &mut [f64]| {
            calls += 1;
            if calls > 1 {
                return Err("broken");
            }
            Ok(rosenbrock(x, g))
        });
        let r = minimize(&mut obj, &[-1.2, 1.0], &OptimOptions::default()).unwrap();
        assert_eq!(r.status, Status::EvaluationFailed);
        assert_eq!(r.x, vec![-1.2, 1.0]);
        // One line search of 10 back-offs; steepest descent from an unmoved
        // point is not retried.
        assert_eq!(r.evals, 1 + LineSearchParams::default().max_evals);
        assert_eq!(r.failed_evals, r.evals - 1);
        assert!(matches!(
            r.last_failure,
            Some(EvalFailure::Objective("broken"))
        ));
    }

    #[test]
    fn failed_start_is_an_error() {
        let mut obj = FnObjective::new(1, |_: &[f64], _: &mut [f64]| {
            Ok::<f64, Infallible>(f64::INFINITY)
        });
        let e = minimize(&mut obj, &[0.0], &OptimOptions::default()).unwrap_err();
        assert!(matches!(
            e,
            OptimError::InitialEvaluation(EvalFailure::NonFiniteValue(_))
        ));
        let mut obj = rosen_obj(2);
        let e = minimize(&mut obj, &[0.0], &OptimOptions::default()).unwrap_err();
        assert!(matches!(
            e,
            OptimError::Dimension {
                expected: 2,
                got: 1
            }
        ));
        let bad = OptimOptions {
            line_search: LineSearchParams {
                rho: 0.6,
                ..LineSearchParams::default()
            },
            ..OptimOptions::default()
        };
        let e = minimize(&mut obj, &[0.0, 0.0], &bad).unwrap_err();
        assert!(matches!(e, OptimError::Options(_)), "{e}");
    }

    #[test]
    fn evaluation_budget_is_exact() {
        for max_evals in [1, 2, 3, 7, 10, 11, 25] {
            let mut calls = 0usize;
            let mut obj = FnObjective::new(10, |x: &[f64], g: &mut [f64]| {
                calls += 1;
                Ok::<f64, Infallible>(rosenbrock(x, g))
            });
            let opts = OptimOptions {
                max_evals,
                ..tight()
            };
            let x0 = vec![-1.2; 10];
            let r = minimize(&mut obj, &x0, &opts).unwrap();
            assert_eq!(r.status, Status::MaxEvals, "max_evals = {max_evals}");
            assert_eq!(r.evals, max_evals);
            assert_eq!(calls, max_evals);
            assert_eq!(r.trace.last().unwrap().evals, max_evals);
        }
    }

    #[test]
    fn iteration_budget_is_exact() {
        for max_iters in [0, 1, 3, 17] {
            let mut obj = rosen_obj(10);
            let opts = OptimOptions {
                max_iters,
                ..tight()
            };
            let r = minimize(&mut obj, &[-1.2; 10], &opts).unwrap();
            assert_eq!(r.status, Status::MaxIters);
            assert_eq!(r.iterations, max_iters);
            assert_eq!(r.trace.len(), max_iters + 1);
            // Monotone: every line search ends no higher than it started.
            for w in r.trace.windows(2) {
                assert!(w[1].f <= w[0].f);
                assert_eq!(w[1].iteration, w[0].iteration + 1);
            }
        }
    }

    #[test]
    fn relative_decrease_test_stops_early() {
        let mut obj = rosen_obj(2);
        let opts = OptimOptions {
            grad_tol: 0.0,
            rel_decrease_tol: 1e-3,
            ..OptimOptions::default()
        };
        let r = minimize(&mut obj, &[-1.2, 1.0], &opts).unwrap();
        assert_eq!(r.status, Status::Converged(Convergence::RelativeDecrease));
        let n = r.trace.len();
        let (prev, last) = (r.trace[n - 2].f, r.trace[n - 1].f);
        assert!(prev - last <= 1e-3 * prev.abs().max(last.abs()).max(1.0));
    }

    #[test]
    fn min_cubic_is_exact_on_a_quadratic() {
        // q(a) = (a - 0.3)², seen from 0 and 1: q(1) - q(0) = 0.4, slopes -0.6, 1.4.
        let prm = LineSearchParams::default();
        let z = min_cubic(1.0, 0.4, -0.6, 1.4, false, &prm);
        assert!((z - 0.3).abs() < 1e-15);
        // Extrapolation is clamped to EXT.
        let z = min_cubic(1.0, -1.0, -1.0, -1.0, true, &prm);
        assert_eq!(z, prm.ext);
    }
}
