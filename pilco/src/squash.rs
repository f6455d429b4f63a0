//! Sinusoidal maps of Gaussian inputs, moment matched in closed form:
//!
//! * [`SineSquash`] is PILCO's `gSat`, the sine saturation that squashes
//!   unbounded controller outputs into `[-u_max, u_max]`:
//!   `u_k = e_k (9 sin(x_{i_k}) + sin(3 x_{i_k})) / 8`, the third-order
//!   Fourier approximation of a hard clip.
//! * [`TrigAugment`] is PILCO's `gTrig`, the angle representation
//!   `[e_1 sin(x_{i_1}), e_1 cos(x_{i_1}), e_2 sin(x_{i_2}), ...]`
//!   (pairs interleaved, as in PILCO).
//!
//! Both are sums of terms `a sin(w x_i + n pi/2)`; at `x ~ N(m, s)` every
//! moment follows from `E[sin(w^T x + phi)] = exp(-w^T s w / 2) sin(w^T m +
//! phi)` and the product rule `sin a sin b = (cos(a - b) - cos(a + b)) / 2`.
//! The shared engine ([`SquashMoments`] is what both return) keeps phases as
//! whole quarter turns, so `cos` is evaluated as `cos`, never as
//! `sin(. + pi/2)` with a rounded `pi/2`.
//!
//! # Outputs and layout
//!
//! For an input of dimension `d` and `n` outputs, [`SquashMoments`] holds the
//! mean `M` (`n`), covariance `S` (`n x n`), `V = s^-1 Cov[x, u]` (`d x n`)
//! and the Jacobians of `M`, `vec(S)`, `vec(V)` (column-major `vec`) with
//! respect to `m` (`d` columns) and `vec(s)` (`d^2` columns, symmetrised).
//! `V` is computed as `E[du/dx]`, which equals `s^-1 Cov[x, u]` for
//! non-singular `s` (Stein's lemma) and stays defined when `s` is singular.
//!
//! Indices are 0-based (PILCO's are 1-based).

use faer::{Col, ColRef, Mat, MatRef};

/// What was wrong with a squashing map or with its Gaussian input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SquashError {
    /// The map has no outputs.
    #[error("no input indices were selected: the map would have no outputs")]
    NoOutputs,
    /// The input dimension is zero.
    #[error("the input dimension is zero")]
    ZeroDimension,
    /// A selected input index is not below the input dimension.
    #[error("selected index {index} (output {output}) is out of range for input dimension {dim}")]
    IndexOutOfRange {
        /// Position in the index list.
        output: usize,
        /// The offending (0-based) index.
        index: usize,
        /// The input dimension.
        dim: usize,
    },
    /// Two lists that must have equal length do not.
    #[error("{what} has length {found}, expected {expected}")]
    LengthMismatch {
        /// Which argument.
        what: &'static str,
        /// The required length.
        expected: usize,
        /// The length given.
        found: usize,
    },
    /// The input covariance is not `d x d`.
    #[error("input covariance is {rows} x {cols}, expected {dim} x {dim}")]
    CovarianceShape {
        /// Rows given.
        rows: usize,
        /// Columns given.
        cols: usize,
        /// The input dimension.
        dim: usize,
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
    /// A saturation bound is not strictly positive.
    #[error("u_max[{output}] is {value}, expected a finite value > 0")]
    NonPositiveBound {
        /// Position in the bound list.
        output: usize,
        /// The value found.
        value: f64,
    },
}

/// Mean, covariance and input-output covariance of a sinusoidal map at a
/// Gaussian input, with all first derivatives (see the module docs for the
/// layout). `d` is the input and `n` the output dimension.
#[derive(Debug, Clone)]
pub struct SquashMoments {
    /// `M = E[u]`, length `n`.
    pub mean: Col<f64>,
    /// `S = Cov[u]`, `n x n`, symmetric.
    pub cov: Mat<f64>,
    /// `V = s^-1 Cov[x, u]`, `d x n`.
    pub v: Mat<f64>,
    /// `dM/dm`, `n x d`.
    pub dmean_dm: Mat<f64>,
    /// `dM/ds`, `n x d^2`, symmetrised.
    pub dmean_ds: Mat<f64>,
    /// `d vec(S) / dm`, `n^2 x d`.
    pub dcov_dm: Mat<f64>,
    /// `d vec(S) / ds`, `n^2 x d^2`, symmetrised.
    pub dcov_ds: Mat<f64>,
    /// `d vec(V) / dm`, `d n x d`.
    pub dv_dm: Mat<f64>,
    /// `d vec(V) / ds`, `d n x d^2`, symmetrised.
    pub dv_ds: Mat<f64>,
}

impl SquashMoments {
    /// Give the matrices back to the per-thread pool ([`crate::pool`]).
    pub(crate) fn recycle(self) {
        for m in [
            self.cov,
            self.v,
            self.dmean_dm,
            self.dmean_ds,
            self.dcov_dm,
            self.dcov_ds,
            self.dv_dm,
            self.dv_ds,
        ] {
            crate::pool::put(m);
        }
    }
}

/// PILCO's `gSat`: `u_k = u_max_k (9 sin(x_{i_k}) + sin(3 x_{i_k})) / 8`.
///
/// Constructed once with [`SineSquash::new`], which checks the indices and
/// bounds; [`SineSquash::moments`] then moment matches it at `N(m, s)`.
#[derive(Debug, Clone, PartialEq)]
pub struct SineSquash {
    dim: usize,
    indices: Vec<usize>,
    u_max: Vec<f64>,
    engine: Sinusoids,
}

impl SineSquash {
    /// Squash inputs `indices` (0-based, into an input of dimension `dim`)
    /// to the bounds `u_max` (one per index, finite and `> 0`).
    pub fn new(dim: usize, indices: Vec<usize>, u_max: Vec<f64>) -> Result<Self, SquashError> {
        check_selection(dim, &indices, &u_max, "u_max")?;
        for (output, &value) in u_max.iter().enumerate() {
            if !(value.is_finite() && value > 0.0) {
                return Err(SquashError::NonPositiveBound { output, value });
            }
        }
        let outputs = indices
            .iter()
            .zip(&u_max)
            .map(|(&index, &e)| {
                vec![
                    Term::new(index, 1.0, 9.0 * e / 8.0, 0),
                    Term::new(index, 3.0, e / 8.0, 0),
                ]
            })
            .collect();
        Ok(Self {
            dim,
            indices,
            u_max,
            engine: Sinusoids { dim, outputs },
        })
    }

    /// Input dimension `d`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Output dimension (the number of squashed inputs).
    pub fn output_dim(&self) -> usize {
        self.indices.len()
    }

    /// The squashed input indices (0-based).
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// The bounds, one per output.
    pub fn u_max(&self) -> &[f64] {
        &self.u_max
    }

    /// The map at a deterministic input.
    pub fn apply(&self, x: ColRef<'_, f64>) -> Result<Col<f64>, SquashError> {
        self.engine.apply(x)
    }

    /// Moments and derivatives at `x ~ N(m, s)`.
    pub fn moments(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<SquashMoments, SquashError> {
        self.engine.moments(m, s)
    }
}

/// PILCO's `gTrig`: for each selected index `i_k` with scale `e_k`, the pair
/// `e_k sin(x_{i_k}), e_k cos(x_{i_k})` (pairs interleaved; `2 I` outputs).
///
/// The outputs replace nothing: as in PILCO, the caller appends them to the
/// state (using `V` for the cross-covariance).
#[derive(Debug, Clone, PartialEq)]
pub struct TrigAugment {
    dim: usize,
    indices: Vec<usize>,
    scales: Vec<f64>,
    engine: Sinusoids,
}

impl TrigAugment {
    /// Angles at `indices` (0-based, into an input of dimension `dim`), with
    /// one finite scale per index (PILCO uses 1).
    pub fn new(dim: usize, indices: Vec<usize>, scales: Vec<f64>) -> Result<Self, SquashError> {
        check_selection(dim, &indices, &scales, "scales")?;
        let outputs = indices
            .iter()
            .zip(&scales)
            .flat_map(|(&index, &e)| {
                [
                    vec![Term::new(index, 1.0, e, 0)],
                    vec![Term::new(index, 1.0, e, 1)],
                ]
            })
            .collect();
        Ok(Self {
            dim,
            indices,
            scales,
            engine: Sinusoids { dim, outputs },
        })
    }

    /// Input dimension `d`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Output dimension, `2 * indices.len()`.
    pub fn output_dim(&self) -> usize {
        2 * self.indices.len()
    }

    /// The angle indices (0-based).
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// The scales, one per angle.
    pub fn scales(&self) -> &[f64] {
        &self.scales
    }

    /// The map at a deterministic input.
    pub fn apply(&self, x: ColRef<'_, f64>) -> Result<Col<f64>, SquashError> {
        self.engine.apply(x)
    }

    /// Moments and derivatives at `x ~ N(m, s)`.
    pub fn moments(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<SquashMoments, SquashError> {
        self.engine.moments(m, s)
    }
}

fn check_selection(
    dim: usize,
    indices: &[usize],
    scales: &[f64],
    scales_name: &'static str,
) -> Result<(), SquashError> {
    if dim == 0 {
        return Err(SquashError::ZeroDimension);
    }
    if indices.is_empty() {
        return Err(SquashError::NoOutputs);
    }
    if scales.len() != indices.len() {
        return Err(SquashError::LengthMismatch {
            what: scales_name,
            expected: indices.len(),
            found: scales.len(),
        });
    }
    for (output, &index) in indices.iter().enumerate() {
        if index >= dim {
            return Err(SquashError::IndexOutOfRange { output, index, dim });
        }
    }
    for (row, &value) in scales.iter().enumerate() {
        if !value.is_finite() {
            return Err(SquashError::NonFinite {
                what: scales_name,
                row,
                col: 0,
                value,
            });
        }
    }
    Ok(())
}

fn check_input(dim: usize, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<(), SquashError> {
    if m.nrows() != dim {
        return Err(SquashError::LengthMismatch {
            what: "input mean",
            expected: dim,
            found: m.nrows(),
        });
    }
    if s.nrows() != dim || s.ncols() != dim {
        return Err(SquashError::CovarianceShape {
            rows: s.nrows(),
            cols: s.ncols(),
            dim,
        });
    }
    for row in 0..dim {
        if !m[row].is_finite() {
            return Err(SquashError::NonFinite {
                what: "input mean",
                row,
                col: 0,
                value: m[row],
            });
        }
    }
    for col in 0..dim {
        for row in 0..dim {
            let value = s[(row, col)];
            if !value.is_finite() {
                return Err(SquashError::NonFinite {
                    what: "input covariance",
                    row,
                    col,
                    value,
                });
            }
        }
    }
    Ok(())
}

/// `amp * sin(freq * x[index] + quarter * pi / 2)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Term {
    index: usize,
    freq: f64,
    amp: f64,
    quarter: u8,
}

impl Term {
    fn new(index: usize, freq: f64, amp: f64, quarter: u8) -> Self {
        Self {
            index,
            freq,
            amp,
            quarter,
        }
    }
}

/// A linear form `w^T x` with at most two non-zero coefficients, on
/// distinct indices.
#[derive(Debug, Clone, Copy)]
struct Lin {
    idx: [usize; 2],
    coef: [f64; 2],
    len: usize,
}

impl Lin {
    fn single(index: usize, coef: f64) -> Self {
        Self {
            idx: [index, index],
            coef: [coef, 0.0],
            len: 1,
        }
    }

    /// `a + sign * b` for single-entry forms, merging equal indices.
    fn combine(a: &Term, b: &Term, sign: f64) -> Self {
        if a.index == b.index {
            Self::single(a.index, a.freq + sign * b.freq)
        } else {
            Self {
                idx: [a.index, b.index],
                coef: [a.freq, sign * b.freq],
                len: 2,
            }
        }
    }

    fn entries(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.idx
            .iter()
            .copied()
            .zip(self.coef.iter().copied())
            .take(self.len)
    }
}

/// `exp(-w^T s w / 2)` and `sin`, `cos` of `w^T m`: enough to evaluate
/// `G(n) = E[sin(w^T x + n pi / 2)]` for every quarter turn `n`.
#[derive(Debug, Clone, Copy)]
struct Wave {
    damp: f64,
    sin: f64,
    cos: f64,
}

impl Wave {
    fn new(lin: &Lin, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Self {
        let mut mean = 0.0;
        let mut var = 0.0;
        for (i, ci) in lin.entries() {
            mean += ci * m[i];
            for (j, cj) in lin.entries() {
                var += ci * cj * s[(i, j)];
            }
        }
        let (sin, cos) = mean.sin_cos();
        Self {
            damp: (-0.5 * var).exp(),
            sin,
            cos,
        }
    }

    /// `E[sin(w^T x + quarter pi / 2)]`.
    fn at(&self, quarter: u8) -> f64 {
        self.damp
            * match quarter % 4 {
                0 => self.sin,
                1 => self.cos,
                2 => -self.sin,
                _ => -self.cos,
            }
    }
}

/// Outputs `u_k = sum_t amp_t sin(freq_t x[index_t] + quarter_t pi / 2)`.
#[derive(Debug, Clone, PartialEq)]
struct Sinusoids {
    dim: usize,
    outputs: Vec<Vec<Term>>,
}

impl Sinusoids {
    fn apply(&self, x: ColRef<'_, f64>) -> Result<Col<f64>, SquashError> {
        if x.nrows() != self.dim {
            return Err(SquashError::LengthMismatch {
                what: "input",
                expected: self.dim,
                found: x.nrows(),
            });
        }
        Ok(Col::from_fn(self.outputs.len(), |k| {
            self.outputs[k]
                .iter()
                .map(|t| {
                    let (sin, cos) = (t.freq * x[t.index]).sin_cos();
                    let wave = Wave {
                        damp: 1.0,
                        sin,
                        cos,
                    };
                    t.amp * wave.at(t.quarter)
                })
                .sum()
        }))
    }

    fn moments(
        &self,
        m: ColRef<'_, f64>,
        s: MatRef<'_, f64>,
    ) -> Result<SquashMoments, SquashError> {
        let d = self.dim;
        check_input(d, m, s)?;
        let n = self.outputs.len();
        let mut out = SquashMoments {
            mean: Col::zeros(n),
            cov: crate::pool::zeros(n, n),
            v: crate::pool::zeros(d, n),
            dmean_dm: crate::pool::zeros(n, d),
            dmean_ds: crate::pool::zeros(n, d * d),
            dcov_dm: crate::pool::zeros(n * n, d),
            dcov_ds: crate::pool::zeros(n * n, d * d),
            dv_dm: crate::pool::zeros(d * n, d),
            dv_ds: crate::pool::zeros(d * n, d * d),
        };

        // First moments. With G(q) = E[sin(w^T x + q pi/2)]:
        // dG/dm = w G(q+1), d2G/dm dm^T = w w^T G(q+2), dG/ds = -w w^T G(q)/2
        // (already symmetric), d(dG/dm)/ds = -w (w w^T) G(q+1)/2.
        for (k, terms) in self.outputs.iter().enumerate() {
            for t in terms {
                let lin = Lin::single(t.index, t.freq);
                let wave = Wave::new(&lin, m, s);
                let q = t.quarter;
                out.mean[k] += t.amp * wave.at(q);
                for (a, ca) in lin.entries() {
                    out.dmean_dm[(k, a)] += t.amp * ca * wave.at(q + 1);
                    for (b, cb) in lin.entries() {
                        out.dmean_ds[(k, a + b * d)] -= 0.5 * t.amp * ca * cb * wave.at(q);
                        // V[:, k] = dM_k/dm^T, so its derivatives are the
                        // second derivatives of M_k.
                        out.dv_dm[(a + k * d, b)] += t.amp * ca * cb * wave.at(q + 2);
                        for (c, cc) in lin.entries() {
                            out.dv_ds[(a + k * d, b + c * d)] -=
                                0.5 * t.amp * ca * cb * cc * wave.at(q + 1);
                        }
                    }
                }
            }
            for a in 0..d {
                out.v[(a, k)] = out.dmean_dm[(k, a)];
            }
        }

        // Second moments: sin(a) sin(b) = (sin(a - b + pi/2) - sin(a + b + pi/2)) / 2.
        for k in 0..n {
            for l in k..n {
                let row = k + l * n;
                let mut second = 0.0;
                for tk in &self.outputs[k] {
                    for tl in &self.outputs[l] {
                        let half = 0.5 * tk.amp * tl.amp;
                        let parts = [
                            (
                                Lin::combine(tk, tl, -1.0),
                                (tk.quarter + 4 - tl.quarter + 1) % 4,
                                half,
                            ),
                            (
                                Lin::combine(tk, tl, 1.0),
                                (tk.quarter + tl.quarter + 1) % 4,
                                -half,
                            ),
                        ];
                        for (lin, q, weight) in parts {
                            let wave = Wave::new(&lin, m, s);
                            second += weight * wave.at(q);
                            for (a, ca) in lin.entries() {
                                out.dcov_dm[(row, a)] += weight * ca * wave.at(q + 1);
                                for (b, cb) in lin.entries() {
                                    out.dcov_ds[(row, a + b * d)] -=
                                        0.5 * weight * ca * cb * wave.at(q);
                                }
                            }
                        }
                    }
                }
                let (mk, ml) = (out.mean[k], out.mean[l]);
                out.cov[(k, l)] = second - mk * ml;
                for a in 0..d {
                    out.dcov_dm[(row, a)] -= out.dmean_dm[(k, a)] * ml + mk * out.dmean_dm[(l, a)];
                }
                for ab in 0..d * d {
                    out.dcov_ds[(row, ab)] -=
                        out.dmean_ds[(k, ab)] * ml + mk * out.dmean_ds[(l, ab)];
                }
                if l != k {
                    let mirror = l + k * n;
                    out.cov[(l, k)] = out.cov[(k, l)];
                    for a in 0..d {
                        out.dcov_dm[(mirror, a)] = out.dcov_dm[(row, a)];
                    }
                    for ab in 0..d * d {
                        out.dcov_ds[(mirror, ab)] = out.dcov_ds[(row, ab)];
                    }
                }
            }
        }
        Ok(out)
    }
}
