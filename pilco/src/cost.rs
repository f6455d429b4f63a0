//! Saturating costs, moment matched at Gaussian states.
//!
//! * [`SaturatingCost`] is PILCO's `lossSat`,
//!   `c(x) = 1 - exp(-(x - z)^T W (x - z) / 2)`, with target `z` and a
//!   symmetric positive semidefinite weight `W`. [`SaturatingCost::on_subset`]
//!   builds one that looks only at selected state coordinates (its `W` is
//!   embedded with zeros). Angles are the caller's business: wrap them, or
//!   cost their `sin`/`cos` (see [`crate::squash::TrigAugment`]).
//! * [`SaturatingSum`] is a sum of saturating costs, e.g. the wide plus
//!   peaked grasping cost. Its variance includes the covariances between the
//!   terms (PILCO's `lossAdd` drops them).
//!
//! Both implement the [`Cost`] trait, which is what the policy optimiser
//! uses. With `q = E[exp(-(x - z)^T W (x - z) / 2)]` at `x ~ N(m, s)`:
//!
//! ```text
//! A = I + s W,   iSpW = W A^-1 (symmetric),   b = iSpW (m - z)
//! q = det(A)^(-1/2) exp(-(m - z)^T b / 2)
//! E[c] = 1 - q,  dE[c]/dm = q b,  dE[c]/ds = q (iSpW - b b^T) / 2
//! ```
//!
//! The second moment is the same formula with `2 W`; the product of two
//! terms is the same formula for the stacked variable `(x, x)` with weight
//! `diag(W_1, W_2)`. `V = s^-1 Cov[x, c]` equals `dE[c]/dm` (Stein's lemma),
//! which is how it is computed, so it stays defined for singular `s`.
//!
//! Derivatives with respect to `s` are symmetrised (see the crate docs); the
//! `d x d` ones are matrices, `dV/ds` is `d x d^2` over `vec(s)`.
//!
//! As in PILCO, a variance below [`VARIANCE_FLOOR`] is reported as 0. Unlike
//! PILCO (which keeps the unclamped derivatives), its derivatives are then 0
//! too, the derivatives of the function actually returned.

use faer::{Col, ColRef, Mat, MatRef, Side};

/// Variances below this are reported as zero (as PILCO does), with zero
/// derivatives.
pub const VARIANCE_FLOOR: f64 = 1e-12;

/// What was wrong with a cost's parameters or with its Gaussian input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CostError {
    /// A length or size does not match.
    #[error("{what} has size {found}, expected {expected}")]
    DimensionMismatch {
        /// Which argument.
        what: &'static str,
        /// The required size.
        expected: usize,
        /// The size given.
        found: usize,
    },
    /// A matrix that must be square is not.
    #[error("{what} is {rows} x {cols}, expected a square matrix")]
    NotSquare {
        /// Which argument.
        what: &'static str,
        /// Rows given.
        rows: usize,
        /// Columns given.
        cols: usize,
    },
    /// An entry is NaN or infinite.
    #[error("{what}[{row}, {col}] is not finite ({value})")]
    NonFinite {
        /// Which argument.
        what: &'static str,
        /// Row of the entry (the position, for a vector).
        row: usize,
        /// Column of the entry (0 for a vector).
        col: usize,
        /// The value found.
        value: f64,
    },
    /// The weight matrix is not symmetric.
    #[error("weight W is not symmetric: W[{row}, {col}] - W[{col}, {row}] = {difference:e}")]
    NotSymmetric {
        /// Row of the worst asymmetric pair.
        row: usize,
        /// Column of the worst asymmetric pair.
        col: usize,
        /// `W[row, col] - W[col, row]`.
        difference: f64,
    },
    /// The weight matrix has a negative eigenvalue.
    #[error("weight W is not positive semidefinite: smallest eigenvalue {min_eigenvalue:e}")]
    NotPositiveSemidefinite {
        /// The smallest eigenvalue of `W`.
        min_eigenvalue: f64,
    },
    /// The eigenvalues of the weight matrix could not be computed.
    #[error("the eigenvalue decomposition of the weight W did not converge")]
    EigenvaluesFailed,
    /// A selected state index is not below the state dimension.
    #[error("selected index {index} is out of range for state dimension {dim}")]
    IndexOutOfRange {
        /// The offending (0-based) index.
        index: usize,
        /// The state dimension.
        dim: usize,
    },
    /// A state index is selected twice.
    #[error("state index {index} is selected twice")]
    DuplicateIndex {
        /// The repeated index.
        index: usize,
    },
    /// The state dimension is zero.
    #[error("the state dimension is zero")]
    ZeroDimension,
    /// A sum of costs has no terms.
    #[error("a sum of costs needs at least one term")]
    EmptySum,
    /// `det(I + s W) <= 0`: the input covariance is not positive semidefinite.
    #[error("det(I + s W) = {determinant:e} is not positive: the input covariance is not positive semidefinite")]
    IndefiniteInput {
        /// The determinant found.
        determinant: f64,
    },
}

/// Expected cost at a Gaussian state, with derivatives; `variance` is filled
/// by [`Cost::expected_with_variance`] for costs that provide it.
#[derive(Debug, Clone)]
pub struct CostMoments {
    /// `E[c(x)]`.
    pub mean: f64,
    /// `dE[c]/dm`, length `d`.
    pub dmean_dm: Col<f64>,
    /// `dE[c]/ds`, `d x d`, symmetric.
    pub dmean_ds: Mat<f64>,
    /// Variance and input-output covariance, when requested and available.
    pub variance: Option<CostVariance>,
}

/// Second-order moments of a cost at a Gaussian state, with derivatives.
#[derive(Debug, Clone)]
pub struct CostVariance {
    /// `Var[c(x)]`, set to 0 (with zero derivatives) below [`VARIANCE_FLOOR`].
    pub variance: f64,
    /// `dVar/dm`, length `d`.
    pub dvariance_dm: Col<f64>,
    /// `dVar/ds`, `d x d`, symmetric.
    pub dvariance_ds: Mat<f64>,
    /// `V = s^-1 Cov[x, c]`, length `d` (PILCO's `C`).
    pub v: Col<f64>,
    /// `dV/dm`, `d x d`.
    pub dv_dm: Mat<f64>,
    /// `dV/ds`, `d x d^2` over the column-major `vec(s)`, symmetrised.
    pub dv_ds: Mat<f64>,
}

/// An immediate cost whose expectation at a Gaussian state is known in
/// closed form, with gradients, as the policy optimiser needs.
///
/// `s` must be symmetric positive semidefinite. Each call checks the sizes
/// of `m` and `s` and that they are finite; an indefinite `s` is reported
/// when it makes `det(I + s W)` non-positive
/// ([`CostError::IndefiniteInput`]), otherwise it is not detected.
pub trait Cost {
    /// The state dimension `d`.
    fn dim(&self) -> usize;

    /// The cost of a deterministic state.
    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError>;

    /// `E[c(x)]` at `x ~ N(m, s)` with its derivatives (`variance: None`).
    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError>;

    /// As [`Cost::expected`], also filling `variance` where the cost can.
    /// The default leaves it `None`.
    fn expected_with_variance(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<CostMoments, CostError> {
        self.expected(m, s)
    }
}

impl<C: Cost + ?Sized> Cost for &C {
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError> {
        (**self).value(x)
    }
    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError> {
        (**self).expected(m, s)
    }
    fn expected_with_variance(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<CostMoments, CostError> {
        (**self).expected_with_variance(m, s)
    }
}

impl<C: Cost + ?Sized> Cost for Box<C> {
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError> {
        (**self).value(x)
    }
    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError> {
        (**self).expected(m, s)
    }
    fn expected_with_variance(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<CostMoments, CostError> {
        (**self).expected_with_variance(m, s)
    }
}

/// PILCO's `lossSat`: `c(x) = 1 - exp(-(x - z)^T W (x - z) / 2)`.
///
/// Checked once at construction: `z` and `W` finite and of matching size,
/// `W` symmetric (to `1e-12` relative; stored exactly symmetrised) and
/// positive semidefinite (to `1e-12` relative).
#[derive(Debug, Clone, PartialEq)]
pub struct SaturatingCost {
    target: Col<f64>,
    weight: Mat<f64>,
}

impl SaturatingCost {
    /// A cost on the whole state, with target `z` and weight `W`.
    pub fn new(target: Col<f64>, weight: Mat<f64>) -> Result<Self, CostError> {
        let d = target.nrows();
        if d == 0 {
            return Err(CostError::ZeroDimension);
        }
        check_col("target z", target.as_ref())?;
        if weight.nrows() != weight.ncols() {
            return Err(CostError::NotSquare {
                what: "weight W",
                rows: weight.nrows(),
                cols: weight.ncols(),
            });
        }
        if weight.nrows() != d {
            return Err(CostError::DimensionMismatch {
                what: "weight W",
                expected: d,
                found: weight.nrows(),
            });
        }
        check_mat("weight W", weight.as_ref())?;
        let weight = checked_weight(weight)?;
        Ok(Self { target, weight })
    }

    /// A cost on the coordinates `indices` (0-based, distinct) of a state of
    /// dimension `dim`: `target` and `weight` are of size `indices.len()`,
    /// and the full-state weight is `weight` embedded with zeros.
    pub fn on_subset(
        dim: usize,
        indices: &[usize],
        target: ColRef<'_, f64>,
        weight: MatRef<'_, f64>,
    ) -> Result<Self, CostError> {
        if dim == 0 {
            return Err(CostError::ZeroDimension);
        }
        let k = indices.len();
        for (p, &index) in indices.iter().enumerate() {
            if index >= dim {
                return Err(CostError::IndexOutOfRange { index, dim });
            }
            if indices[..p].contains(&index) {
                return Err(CostError::DuplicateIndex { index });
            }
        }
        if target.nrows() != k {
            return Err(CostError::DimensionMismatch {
                what: "target z",
                expected: k,
                found: target.nrows(),
            });
        }
        if weight.nrows() != k || weight.ncols() != k {
            return Err(CostError::DimensionMismatch {
                what: "weight W",
                expected: k,
                found: if weight.nrows() != k {
                    weight.nrows()
                } else {
                    weight.ncols()
                },
            });
        }
        let mut z = Col::<f64>::zeros(dim);
        let mut w = Mat::<f64>::zeros(dim, dim);
        for (p, &i) in indices.iter().enumerate() {
            z[i] = target[p];
            for (q, &j) in indices.iter().enumerate() {
                w[(i, j)] = weight[(p, q)];
            }
        }
        Self::new(z, w)
    }

    /// The target `z` (full state; zero off the subset).
    pub fn target(&self) -> ColRef<'_, f64> {
        self.target.as_ref()
    }

    /// The weight `W` (full state, symmetric).
    pub fn weight(&self) -> MatRef<'_, f64> {
        self.weight.as_ref()
    }

    /// Mean and its derivatives, the bump behind them, and the unclamped
    /// second-order terms if `with_variance`.
    fn moments(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
        with_variance: bool,
    ) -> Result<(CostMoments, Bump, Option<CostVariance>), CostError> {
        let d = self.target.nrows();
        let e = bump(m, s, self.target.as_ref(), self.weight.as_ref())?;
        let mean = CostMoments {
            mean: 1.0 - e.q,
            dmean_dm: Col::from_fn(d, |i| -e.dq_dm[i]),
            dmean_ds: Mat::from_fn(d, d, |i, j| -e.dq_ds[(i, j)]),
            variance: None,
        };
        if !with_variance {
            return Ok((mean, e, None));
        }
        let w2 = Mat::from_fn(d, d, |i, j| 2.0 * self.weight[(i, j)]);
        let e2 = bump(m, s, self.target.as_ref(), w2.as_ref())?;
        let q = e.q;
        let variance = e2.q - q * q;
        let dvariance_dm = Col::from_fn(d, |i| e2.dq_dm[i] - 2.0 * q * e.dq_dm[i]);
        let dvariance_ds = Mat::from_fn(d, d, |i, j| e2.dq_ds[(i, j)] - 2.0 * q * e.dq_ds[(i, j)]);
        // V = dE[c]/dm = q b; its derivatives are the Hessian of E[c] and
        // d(q b_i)/ds_kl = b_i dq/ds_kl - q (iSpW_ik b_l + iSpW_il b_k) / 2.
        let b = &e.b;
        let isw = &e.isw;
        let v = Col::from_fn(d, |i| q * b[i]);
        let dv_dm = Mat::from_fn(d, d, |i, j| q * (isw[(i, j)] - b[i] * b[j]));
        let dv_ds = Mat::from_fn(d, d * d, |i, kl| {
            let (k, l) = (kl % d, kl / d);
            b[i] * e.dq_ds[(k, l)] - 0.5 * q * (isw[(i, k)] * b[l] + isw[(i, l)] * b[k])
        });
        let second = CostVariance {
            variance,
            dvariance_dm,
            dvariance_ds,
            v,
            dv_dm,
            dv_ds,
        };
        Ok((mean, e, Some(second)))
    }
}

impl Cost for SaturatingCost {
    fn dim(&self) -> usize {
        self.target.nrows()
    }

    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError> {
        let d = self.dim();
        if x.nrows() != d {
            return Err(CostError::DimensionMismatch {
                what: "state",
                expected: d,
                found: x.nrows(),
            });
        }
        check_col("state", x)?;
        let r = Col::from_fn(d, |i| x[i] - self.target[i]);
        let mut quad = 0.0;
        for j in 0..d {
            for i in 0..d {
                quad += r[i] * self.weight[(i, j)] * r[j];
            }
        }
        Ok(1.0 - (-0.5 * quad).exp())
    }

    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError> {
        check_input(self.dim(), m, s)?;
        Ok(self.moments(m, s, false)?.0)
    }

    fn expected_with_variance(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<CostMoments, CostError> {
        check_input(self.dim(), m, s)?;
        let (mut out, _, second) = self.moments(m, s, true)?;
        out.variance = second.map(clamp_variance);
        Ok(out)
    }
}

/// A sum of saturating costs on the same state, e.g. a wide one for robust
/// learning plus a peaked one for accuracy.
#[derive(Debug, Clone, PartialEq)]
pub struct SaturatingSum {
    terms: Vec<SaturatingCost>,
}

impl SaturatingSum {
    /// The sum of `terms` (at least one, all of the same state dimension).
    pub fn new(terms: Vec<SaturatingCost>) -> Result<Self, CostError> {
        let first = terms.first().ok_or(CostError::EmptySum)?;
        let d = first.dim();
        for t in &terms {
            if t.dim() != d {
                return Err(CostError::DimensionMismatch {
                    what: "term of the cost sum",
                    expected: d,
                    found: t.dim(),
                });
            }
        }
        Ok(Self { terms })
    }

    /// The terms.
    pub fn terms(&self) -> &[SaturatingCost] {
        &self.terms
    }
}

impl Cost for SaturatingSum {
    fn dim(&self) -> usize {
        self.terms[0].dim()
    }

    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError> {
        self.terms.iter().map(|t| t.value(x)).sum()
    }

    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError> {
        check_input(self.dim(), m, s)?;
        let d = self.dim();
        let mut out = CostMoments {
            mean: 0.0,
            dmean_dm: Col::zeros(d),
            dmean_ds: Mat::zeros(d, d),
            variance: None,
        };
        for t in &self.terms {
            let (one, _, _) = t.moments(m, s, false)?;
            add_mean(&mut out, &one);
        }
        Ok(out)
    }

    fn expected_with_variance(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<CostMoments, CostError> {
        check_input(self.dim(), m, s)?;
        let d = self.dim();
        let mut out = CostMoments {
            mean: 0.0,
            dmean_dm: Col::zeros(d),
            dmean_ds: Mat::zeros(d, d),
            variance: None,
        };
        let mut second = CostVariance {
            variance: 0.0,
            dvariance_dm: Col::zeros(d),
            dvariance_ds: Mat::zeros(d, d),
            v: Col::zeros(d),
            dv_dm: Mat::zeros(d, d),
            dv_ds: Mat::zeros(d, d * d),
        };
        let mut bumps = Vec::with_capacity(self.terms.len());
        for t in &self.terms {
            let (one, e, var) = t.moments(m, s, true)?;
            add_mean(&mut out, &one);
            if let Some(var) = var {
                second.variance += var.variance;
                second.dvariance_dm += &var.dvariance_dm;
                second.dvariance_ds += &var.dvariance_ds;
                second.v += &var.v;
                second.dv_dm += &var.dv_dm;
                second.dv_ds += &var.dv_ds;
            }
            bumps.push(e);
        }
        // Var[sum_i c_i] = sum_i Var[c_i] + 2 sum_{i<j} (E[e_i e_j] - q_i q_j),
        // with e_i = 1 - c_i the Gaussian bumps.
        for i in 0..self.terms.len() {
            for j in i + 1..self.terms.len() {
                let p = pair_bump(m, s, &self.terms[i], &self.terms[j])?;
                let (ei, ej) = (&bumps[i], &bumps[j]);
                second.variance += 2.0 * (p.q - ei.q * ej.q);
                for a in 0..d {
                    second.dvariance_dm[a] +=
                        2.0 * (p.dq_dm[a] - ei.dq_dm[a] * ej.q - ei.q * ej.dq_dm[a]);
                    for b in 0..d {
                        second.dvariance_ds[(a, b)] += 2.0
                            * (p.dq_ds[(a, b)] - ei.dq_ds[(a, b)] * ej.q - ei.q * ej.dq_ds[(a, b)]);
                    }
                }
            }
        }
        out.variance = Some(clamp_variance(second));
        Ok(out)
    }
}

fn add_mean(out: &mut CostMoments, one: &CostMoments) {
    out.mean += one.mean;
    out.dmean_dm += &one.dmean_dm;
    out.dmean_ds += &one.dmean_ds;
}

fn clamp_variance(mut second: CostVariance) -> CostVariance {
    if second.variance < VARIANCE_FLOOR {
        second.variance = 0.0;
        second.dvariance_dm.fill(0.0);
        second.dvariance_ds.fill(0.0);
    }
    second
}

/// `q = E[exp(-(x - z)^T W (x - z) / 2)]` at `x ~ N(m, s)` and its
/// (symmetrised) derivatives, with the intermediates `b` and `iSpW`.
#[derive(Debug, Clone)]
struct Bump {
    q: f64,
    dq_dm: Col<f64>,
    dq_ds: Mat<f64>,
    b: Col<f64>,
    isw: Mat<f64>,
}

fn bump(
    m: ColRef<'_, f64>,
    s: MatRef<'_, f64>,
    z: ColRef<'_, f64>,
    w: MatRef<'_, f64>,
) -> Result<Bump, CostError> {
    let d = m.nrows();
    // A = I + S W, column-major, then its LU factors in place.
    let mut a = vec![0.0; d * d];
    for j in 0..d {
        for i in 0..d {
            a[i + j * d] = (0..d).map(|k| s[(i, k)] * w[(k, j)]).sum::<f64>();
        }
        a[j + j * d] += 1.0;
    }
    let mut perm: Vec<usize> = (0..d).collect();
    let determinant = lu_in_place(&mut a, d, &mut perm);
    if !(determinant.is_finite() && determinant > 0.0) {
        return Err(CostError::IndefiniteInput { determinant });
    }
    // iSpW = W A^-1 solves A^T iSpW^T = W^T = W; symmetric in exact
    // arithmetic, so symmetrise away the rounding.
    let isw_t = lu_solve_transpose(&a, d, &perm, w);
    let isw = Mat::from_fn(d, d, |i, j| 0.5 * (isw_t[(i, j)] + isw_t[(j, i)]));
    let r = Col::from_fn(d, |i| m[i] - z[i]);
    let b = Col::from_fn(d, |i| (0..d).map(|j| isw[(i, j)] * r[j]).sum::<f64>());
    let quad: f64 = (0..d).map(|i| r[i] * b[i]).sum();
    let q = (-0.5 * quad).exp() / determinant.sqrt();
    if !q.is_finite() {
        return Err(CostError::IndefiniteInput { determinant });
    }
    Ok(Bump {
        q,
        dq_dm: Col::from_fn(d, |i| -q * b[i]),
        dq_ds: Mat::from_fn(d, d, |i, j| 0.5 * q * (b[i] * b[j] - isw[(i, j)])),
        b,
        isw,
    })
}

/// LU factorisation with partial pivoting of the `d x d` column-major `a`
/// in place (`P A = L U`, `L` unit lower, `perm[i]` the row of `A` in row
/// `i` of `P A`); returns `det A`. The cost's matrices are a few states
/// across: a plain loop, without the allocations of a library call.
fn lu_in_place(a: &mut [f64], d: usize, perm: &mut [usize]) -> f64 {
    let mut det = 1.0;
    for k in 0..d {
        let mut p = k;
        for i in k + 1..d {
            if a[i + k * d].abs() > a[p + k * d].abs() {
                p = i;
            }
        }
        if p != k {
            for j in 0..d {
                a.swap(k + j * d, p + j * d);
            }
            perm.swap(k, p);
            det = -det;
        }
        let pivot = a[k + k * d];
        det *= pivot;
        if pivot == 0.0 {
            return det;
        }
        for i in k + 1..d {
            a[i + k * d] /= pivot;
        }
        for j in k + 1..d {
            let akj = a[k + j * d];
            for i in k + 1..d {
                a[i + j * d] -= a[i + k * d] * akj;
            }
        }
    }
    det
}

/// `X` with `Aᵀ X = W`, from [`lu_in_place`]'s factors of `A`:
/// `Aᵀ = Uᵀ Lᵀ P`, so `Uᵀ V = W`, `Lᵀ Y = V` and `X = Pᵀ Y`.
fn lu_solve_transpose(lu: &[f64], d: usize, perm: &[usize], w: MatRef<'_, f64>) -> Mat<f64> {
    let mut y = Mat::<f64>::zeros(d, w.ncols());
    for c in 0..w.ncols() {
        let col = y.col_as_slice_mut(c);
        for k in 0..d {
            let mut v = w[(k, c)];
            for i in 0..k {
                v -= lu[i + k * d] * col[i];
            }
            col[k] = v / lu[k + k * d];
        }
        for k in (0..d).rev() {
            let mut v = col[k];
            for i in k + 1..d {
                v -= lu[i + k * d] * col[i];
            }
            col[k] = v;
        }
    }
    // Row i of P A is row perm[i] of A: X[perm[i], :] = Y[i, :].
    let mut x = Mat::<f64>::zeros(d, w.ncols());
    for (i, &pi) in perm.iter().enumerate() {
        for c in 0..w.ncols() {
            x[(pi, c)] = y[(i, c)];
        }
    }
    x
}

/// `E[e_1(x) e_2(x)]` for two saturating costs' bumps: one bump of the
/// stacked variable `y = (x, x) ~ N((m, m), [s s; s s])` with target
/// `(z_1, z_2)` and weight `diag(W_1, W_2)`; derivatives pulled back to
/// `(m, s)` by summing the blocks.
fn pair_bump(
    m: ColRef<'_, f64>,
    s: MatRef<'_, f64>,
    one: &SaturatingCost,
    two: &SaturatingCost,
) -> Result<Bump, CostError> {
    let d = m.nrows();
    let my = Col::from_fn(2 * d, |i| m[i % d]);
    let sy = Mat::from_fn(2 * d, 2 * d, |i, j| s[(i % d, j % d)]);
    let zy = Col::from_fn(2 * d, |i| {
        if i < d {
            one.target[i]
        } else {
            two.target[i - d]
        }
    });
    let wy = Mat::from_fn(2 * d, 2 * d, |i, j| match (i < d, j < d) {
        (true, true) => one.weight[(i, j)],
        (false, false) => two.weight[(i - d, j - d)],
        _ => 0.0,
    });
    let e = bump(my.as_ref(), sy.as_ref(), zy.as_ref(), wy.as_ref())?;
    Ok(Bump {
        q: e.q,
        dq_dm: Col::from_fn(d, |i| e.dq_dm[i] + e.dq_dm[i + d]),
        // Grouped so that entries (i, j) and (j, i) round identically.
        dq_ds: Mat::from_fn(d, d, |i, j| {
            (e.dq_ds[(i, j)] + e.dq_ds[(i + d, j + d)])
                + (e.dq_ds[(i + d, j)] + e.dq_ds[(i, j + d)])
        }),
        // Not meaningful for the product; unused.
        b: Col::zeros(0),
        isw: Mat::zeros(0, 0),
    })
}

fn check_col(what: &'static str, x: ColRef<'_, f64>) -> Result<(), CostError> {
    for row in 0..x.nrows() {
        if !x[row].is_finite() {
            return Err(CostError::NonFinite {
                what,
                row,
                col: 0,
                value: x[row],
            });
        }
    }
    Ok(())
}

fn check_mat(what: &'static str, x: MatRef<'_, f64>) -> Result<(), CostError> {
    for col in 0..x.ncols() {
        for row in 0..x.nrows() {
            let value = x[(row, col)];
            if !value.is_finite() {
                return Err(CostError::NonFinite {
                    what,
                    row,
                    col,
                    value,
                });
            }
        }
    }
    Ok(())
}

fn check_input(d: usize, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<(), CostError> {
    if m.nrows() != d {
        return Err(CostError::DimensionMismatch {
            what: "input mean",
            expected: d,
            found: m.nrows(),
        });
    }
    if s.nrows() != s.ncols() {
        return Err(CostError::NotSquare {
            what: "input covariance",
            rows: s.nrows(),
            cols: s.ncols(),
        });
    }
    if s.nrows() != d {
        return Err(CostError::DimensionMismatch {
            what: "input covariance",
            expected: d,
            found: s.nrows(),
        });
    }
    check_col("input mean", m)?;
    check_mat("input covariance", s)
}

/// Checks symmetry and positive semidefiniteness; returns `W` exactly
/// symmetrised.
fn checked_weight(w: Mat<f64>) -> Result<Mat<f64>, CostError> {
    let d = w.nrows();
    let scale = (0..d)
        .flat_map(|j| (0..d).map(move |i| (i, j)))
        .fold(0.0_f64, |acc, (i, j)| acc.max(w[(i, j)].abs()));
    let mut worst = (0, 0, 0.0_f64);
    for j in 0..d {
        for i in 0..d {
            let diff = w[(i, j)] - w[(j, i)];
            if diff.abs() > worst.2.abs() {
                worst = (i, j, diff);
            }
        }
    }
    if worst.2.abs() > 1e-12 * scale {
        return Err(CostError::NotSymmetric {
            row: worst.0,
            col: worst.1,
            difference: worst.2,
        });
    }
    let w = Mat::from_fn(d, d, |i, j| 0.5 * (w[(i, j)] + w[(j, i)]));
    let eigenvalues = w
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|_| CostError::EigenvaluesFailed)?;
    let min_eigenvalue = eigenvalues.iter().copied().fold(f64::INFINITY, f64::min);
    let max_abs = eigenvalues.iter().fold(0.0_f64, |acc, x| acc.max(x.abs()));
    if min_eigenvalue < -1e-12 * max_abs {
        return Err(CostError::NotPositiveSemidefinite { min_eigenvalue });
    }
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::linalg::solvers::Solve;

    /// The hand LU against faer's: the determinant and the solve of
    /// `Aᵀ X = W` agree to rounding (both are partial-pivoting LU; on these
    /// seeded, moderately conditioned matrices 1e-12 for the determinant
    /// and 1e-10 of the largest entry for the solve are far above it), on
    /// matrices that need row exchanges; a singular one gives 0.
    #[test]
    fn small_lu_matches_faer() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x1234_5678_9abc_def1_u64);
        let mut unif = move || rng.gen_range(-1.0_f64..1.0);
        for d in [1, 2, 3, 5, 9] {
            for trial in 0..20 {
                // Small diagonal: pivoting is needed.
                let a = Mat::from_fn(d, d, |i, j| {
                    unif() + if i == j { 0.05 * trial as f64 } else { 0.0 }
                });
                let w = Mat::from_fn(d, d + 1, |_, _| unif());
                let mut lu = vec![0.0; d * d];
                for j in 0..d {
                    for i in 0..d {
                        lu[i + j * d] = a[(i, j)];
                    }
                }
                let mut perm: Vec<usize> = (0..d).collect();
                let det = lu_in_place(&mut lu, d, &mut perm);
                let det_ref = a.determinant();
                assert!(
                    (det - det_ref).abs() <= 1e-12 * det_ref.abs().max(1e-3),
                    "d {d}: det {det} vs {det_ref}"
                );
                let x = lu_solve_transpose(&lu, d, &perm, w.as_ref());
                let x_ref = a.partial_piv_lu().solve_transpose(&w);
                let scale = (0..d)
                    .flat_map(|i| (0..d + 1).map(move |c| (i, c)))
                    .fold(0.0_f64, |m, (i, c)| m.max(x_ref[(i, c)].abs()));
                for i in 0..d {
                    for c in 0..d + 1 {
                        assert!(
                            (x[(i, c)] - x_ref[(i, c)]).abs() <= 1e-10 * scale,
                            "d {d}, trial {trial}: X[{i},{c}] {} vs {}",
                            x[(i, c)],
                            x_ref[(i, c)]
                        );
                    }
                }
            }
        }
        let singular = [1.0, 2.0, 2.0, 4.0];
        let mut lu = singular.to_vec();
        let mut perm = vec![0, 1];
        assert_eq!(lu_in_place(&mut lu, 2, &mut perm), 0.0);
    }
}
