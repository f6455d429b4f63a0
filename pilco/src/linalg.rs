//! Small dense linear-algebra helpers over faer: jittered Cholesky with a
//! typed error, SPD inverses and log-determinants, `vec` index arithmetic.

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, MatRef, Side};

/// Relative jitters tried, in order, when a Cholesky factorisation fails.
/// Each is multiplied by the mean of the diagonal.
pub const JITTER_LADDER: [f64; 6] = [0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4];

/// A matrix that should have been symmetric positive definite was not.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LinalgError {
    /// Cholesky failed at every jitter of the ladder.
    #[error(
        "{what} ({n}x{n}) is not positive definite: Cholesky failed at pivot {pivot} \
         with every jitter tried (absolute jitters {tried:?})"
    )]
    NotPositiveDefinite {
        /// What the matrix was (for the message), e.g. "kernel matrix of output 2".
        what: String,
        /// Its size.
        n: usize,
        /// The pivot index at which the last attempt failed.
        pivot: usize,
        /// The absolute jitters that were added to the diagonal.
        tried: Vec<f64>,
    },
    /// The matrix held a NaN or an infinity.
    #[error("{what} holds a non-finite entry at ({row}, {col})")]
    NonFinite {
        /// What the matrix was.
        what: String,
        /// Row of the first offending entry.
        row: usize,
        /// Column of the first offending entry.
        col: usize,
    },
}

/// A Cholesky factor `A + jitter I = L Lᵀ` with the jitter that was needed.
#[derive(Debug, Clone)]
pub struct Cholesky {
    /// Lower-triangular factor.
    pub l: Mat<f64>,
    /// Absolute jitter added to the diagonal (0 when none was needed).
    pub jitter: f64,
}

impl Cholesky {
    /// Factor `a`, escalating the jitter along [`JITTER_LADDER`].
    pub fn new_jittered(a: MatRef<'_, f64>, what: &str) -> Result<Self, LinalgError> {
        check_finite(a, what)?;
        let n = a.nrows();
        let mean_diag = if n == 0 {
            1.0
        } else {
            (0..n).map(|i| a[(i, i)].abs()).sum::<f64>() / n as f64
        };
        let scale = if mean_diag > 0.0 { mean_diag } else { 1.0 };
        let mut tried = Vec::with_capacity(JITTER_LADDER.len());
        let mut pivot = 0;
        for rel in JITTER_LADDER {
            let jitter = rel * scale;
            tried.push(jitter);
            let mut m = a.to_owned();
            for i in 0..n {
                m[(i, i)] += jitter;
            }
            match m.llt(Side::Lower) {
                Ok(llt) => {
                    return Ok(Self {
                        l: llt.L().to_owned(),
                        jitter,
                    })
                }
                Err(faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }) => {
                    pivot = index;
                }
            }
        }
        Err(LinalgError::NotPositiveDefinite {
            what: what.to_string(),
            n,
            pivot,
            tried,
        })
    }

    /// Factor without jitter; an error if `a` is not numerically SPD.
    pub fn new_exact(a: MatRef<'_, f64>, what: &str) -> Result<Self, LinalgError> {
        check_finite(a, what)?;
        match a.llt(Side::Lower) {
            Ok(llt) => Ok(Self {
                l: llt.L().to_owned(),
                jitter: 0.0,
            }),
            Err(faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }) => {
                Err(LinalgError::NotPositiveDefinite {
                    what: what.to_string(),
                    n: a.nrows(),
                    pivot: index,
                    tried: vec![0.0],
                })
            }
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.l.nrows()
    }

    /// `log det(A + jitter I)`.
    pub fn log_det(&self) -> f64 {
        2.0 * (0..self.dim()).map(|i| self.l[(i, i)].ln()).sum::<f64>()
    }

    /// Solve `(A + jitter I) X = B`.
    pub fn solve(&self, b: MatRef<'_, f64>) -> Mat<f64> {
        let mut x = b.to_owned();
        self.solve_in_place(&mut x);
        x
    }

    /// Solve in place.
    pub fn solve_in_place(&self, x: &mut Mat<f64>) {
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            self.l.as_ref(),
            x.as_mut(),
            faer::Par::Seq,
        );
        faer::linalg::triangular_solve::solve_upper_triangular_in_place(
            self.l.transpose(),
            x.as_mut(),
            faer::Par::Seq,
        );
    }

    /// Solve for a vector.
    pub fn solve_vec(&self, b: &[f64]) -> Vec<f64> {
        let mut x = Mat::from_fn(b.len(), 1, |i, _| b[i]);
        self.solve_in_place(&mut x);
        (0..b.len()).map(|i| x[(i, 0)]).collect()
    }

    /// `(A + jitter I)^-1`, symmetrised.
    pub fn inverse(&self) -> Mat<f64> {
        let n = self.dim();
        let mut inv = Mat::<f64>::identity(n, n);
        self.solve_in_place(&mut inv);
        symmetrise(&mut inv);
        inv
    }
}

/// Up to this size [`spd_inverse_logdet_into`] factors by hand on the stack.
const SMALL_SPD: usize = 24;

/// The inverse (written to `inv`, resized if needed, symmetric) and the
/// log-determinant of a symmetric positive definite `a`, as
/// [`spd_inverse_logdet`] computes them, but for `n <= 24` by a hand
/// Cholesky on the stack: no allocation and no solver dispatch, which at
/// the `D x D` sizes of moment matching cost more than the arithmetic.
/// `what` names the matrix in an error and is only evaluated on failure.
pub fn spd_inverse_logdet_into(
    a: MatRef<'_, f64>,
    inv: &mut Mat<f64>,
    what: impl FnOnce() -> String,
) -> Result<f64, LinalgError> {
    let n = a.nrows();
    if n > SMALL_SPD || a.ncols() != n {
        let (i, ld) = spd_inverse_logdet(a, &what())?;
        *inv = i;
        return Ok(ld);
    }
    if inv.nrows() != n || inv.ncols() != n {
        *inv = Mat::zeros(n, n);
    }
    // Stack buffers sized to the matrix (zeroing 2 x 24² entries for a 3 x 3
    // input cost more than the factorisation); the arithmetic is the same
    // whichever buffer holds it.
    if n <= 4 {
        small_spd_inverse_logdet::<16>(a, inv, what)
    } else if n <= 8 {
        small_spd_inverse_logdet::<64>(a, inv, what)
    } else {
        small_spd_inverse_logdet::<{ SMALL_SPD * SMALL_SPD }>(a, inv, what)
    }
}

/// [`spd_inverse_logdet_into`] for `n² <= CAP`, with `L` and `L⁻¹` in
/// row-major stack buffers of stride `n`.
#[inline(always)]
fn small_spd_inverse_logdet<const CAP: usize>(
    a: MatRef<'_, f64>,
    inv: &mut Mat<f64>,
    what: impl FnOnce() -> String,
) -> Result<f64, LinalgError> {
    let n = a.nrows();
    // Lower factor L, then L⁻¹, then L⁻ᵀ L⁻¹.
    let mut l = [0.0_f64; CAP];
    let mut log_det = 0.0;
    for j in 0..n {
        for i in j..n {
            let aij = a[(i, j)];
            if !aij.is_finite() {
                return Err(LinalgError::NonFinite {
                    what: what(),
                    row: i,
                    col: j,
                });
            }
            let mut s = aij;
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return Err(LinalgError::NotPositiveDefinite {
                        what: what(),
                        n,
                        pivot: j,
                        tried: vec![0.0],
                    });
                }
                let d = s.sqrt();
                l[j * n + j] = d;
                log_det += 2.0 * d.ln();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    // M = L⁻¹ (lower), column by column.
    let mut m = [0.0_f64; CAP];
    for j in 0..n {
        m[j * n + j] = 1.0 / l[j * n + j];
        for i in j + 1..n {
            let mut s = 0.0;
            for k in j..i {
                s -= l[i * n + k] * m[k * n + j];
            }
            m[i * n + j] = s / l[i * n + i];
        }
    }
    // inv = Mᵀ M: inv_ij = Σ_{k ≥ max(i, j)} M_ki M_kj.
    for j in 0..n {
        for i in j..n {
            let mut s = 0.0;
            for k in i..n {
                s += m[k * n + i] * m[k * n + j];
            }
            inv[(i, j)] = s;
            inv[(j, i)] = s;
        }
    }
    Ok(log_det)
}

#[cfg(test)]
mod small_spd_tests {
    use super::{spd_inverse_logdet, spd_inverse_logdet_into, LinalgError};
    use faer::Mat;

    #[test]
    fn small_spd_inverse_matches_faer() {
        for n in [1, 2, 3, 7, 18, 24, 30] {
            let b = Mat::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 5) as f64 * 0.3 - 0.5);
            let mut a = &b * b.transpose();
            for i in 0..n {
                a[(i, i)] += 0.5;
            }
            let (want, ld_want) = spd_inverse_logdet(a.as_ref(), "a").unwrap();
            let mut got = Mat::zeros(0, 0);
            let ld = spd_inverse_logdet_into(a.as_ref(), &mut got, || "a".into()).unwrap();
            // Both are backward stable; cond(a) <= ~1e3 here.
            assert!(
                (&got - &want).norm_max() <= 1e-12 * want.norm_max(),
                "n = {n}"
            );
            assert!(
                (ld - ld_want).abs() <= 1e-12 * ld_want.abs().max(1.0),
                "n = {n}"
            );
        }
        let mut a = Mat::<f64>::identity(3, 3);
        a[(2, 2)] = -1.0;
        let mut inv = Mat::zeros(3, 3);
        let err = spd_inverse_logdet_into(a.as_ref(), &mut inv, || "m".into()).unwrap_err();
        assert!(matches!(
            err,
            LinalgError::NotPositiveDefinite { pivot: 2, .. }
        ));
    }
}

/// Inverse and log-determinant of a small SPD matrix (no jitter).
pub fn spd_inverse_logdet(a: MatRef<'_, f64>, what: &str) -> Result<(Mat<f64>, f64), LinalgError> {
    let ch = Cholesky::new_exact(a, what)?;
    Ok((ch.inverse(), ch.log_det()))
}

/// Inverse of a small SPD matrix through faer's LLᵀ (no jitter).
pub fn spd_inverse(a: MatRef<'_, f64>, what: &str) -> Result<Mat<f64>, LinalgError> {
    check_finite(a, what)?;
    match a.llt(Side::Lower) {
        Ok(llt) => {
            let mut inv = llt.inverse();
            symmetrise(&mut inv);
            Ok(inv)
        }
        Err(faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }) => {
            Err(LinalgError::NotPositiveDefinite {
                what: what.to_string(),
                n: a.nrows(),
                pivot: index,
                tried: vec![0.0],
            })
        }
    }
}

/// Replace `a` by `(a + aᵀ)/2`.
pub fn symmetrise(a: &mut Mat<f64>) {
    let n = a.nrows();
    for j in 0..n {
        for i in (j + 1)..n {
            let v = 0.5 * (a[(i, j)] + a[(j, i)]);
            a[(i, j)] = v;
            a[(j, i)] = v;
        }
    }
}

/// First non-finite entry, as an error.
pub fn check_finite(a: MatRef<'_, f64>, what: &str) -> Result<(), LinalgError> {
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            if !a[(i, j)].is_finite() {
                return Err(LinalgError::NonFinite {
                    what: what.to_string(),
                    row: i,
                    col: j,
                });
            }
        }
    }
    Ok(())
}

/// Column-major `vec` index of entry `(i, j)` of a matrix with `rows` rows.
#[inline]
pub const fn vec_index(i: usize, j: usize, rows: usize) -> usize {
    i + rows * j
}

/// Symmetrise the columns of a Jacobian with respect to a `d x d` covariance:
/// columns `(k, l)` and `(l, k)` both become their mean.
pub fn symmetrise_cov_columns(jac: &mut Mat<f64>, d: usize) {
    for k in 0..d {
        for l in (k + 1)..d {
            let c1 = vec_index(k, l, d);
            let c2 = vec_index(l, k, d);
            for r in 0..jac.nrows() {
                let v = 0.5 * (jac[(r, c1)] + jac[(r, c2)]);
                jac[(r, c1)] = v;
                jac[(r, c2)] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_reconstructs_within_n_eps() {
        let n = 6;
        let b = Mat::from_fn(n, n, |i, j| {
            ((i * 7 + j * 3) % 5) as f64 - 2.0 + (i == j) as u8 as f64
        });
        let a = &b * b.transpose() + Mat::<f64>::identity(n, n);
        let ch = Cholesky::new_jittered(a.as_ref(), "test").unwrap();
        assert_eq!(ch.jitter, 0.0);
        let r = &ch.l * ch.l.transpose();
        let scale = (0..n).map(|i| a[(i, i)]).fold(0.0, f64::max);
        for i in 0..n {
            for j in 0..n {
                assert!((r[(i, j)] - a[(i, j)]).abs() <= n as f64 * f64::EPSILON * scale * 4.0);
            }
        }
        let inv = ch.inverse();
        let id = &inv * &a;
        for i in 0..n {
            for j in 0..n {
                let e = if i == j { 1.0 } else { 0.0 };
                assert!((id[(i, j)] - e).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn jitter_escalates_on_singular_and_errors_on_indefinite() {
        // Rank one: needs jitter.
        let v = [1.0, 2.0, 3.0];
        let a = Mat::from_fn(3, 3, |i, j| v[i] * v[j]);
        let ch = Cholesky::new_jittered(a.as_ref(), "rank one").unwrap();
        assert!(ch.jitter > 0.0);
        // Indefinite: fails with every jitter and says so.
        let mut b = Mat::<f64>::identity(3, 3);
        b[(2, 2)] = -1.0;
        let err = Cholesky::new_jittered(b.as_ref(), "indefinite test matrix").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("indefinite test matrix"), "{msg}");
        assert!(msg.contains("jitter"), "{msg}");
        match err {
            LinalgError::NotPositiveDefinite { tried, pivot, .. } => {
                assert_eq!(tried.len(), JITTER_LADDER.len());
                assert_eq!(pivot, 2);
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn non_finite_is_reported_with_position() {
        let mut a = Mat::<f64>::identity(2, 2);
        a[(1, 0)] = f64::NAN;
        let err = Cholesky::new_jittered(a.as_ref(), "m").unwrap_err();
        assert_eq!(
            err,
            LinalgError::NonFinite {
                what: "m".into(),
                row: 1,
                col: 0
            }
        );
    }
}

/// Products of at most this many multiply-adds go through the hand loops
/// of [`matmul_small`]: below it, faer's dispatch and packing cost more
/// than the product (the `n x D` by `D x n` products at `D = 3` and all
/// `D x D` products of moment matching).
pub const SMALL_PRODUCT: usize = 32 * 1024;

/// `dst = alpha lhs rhs` (`accumulate == false`) or `dst += alpha lhs rhs`,
/// by hand loops when the product is small ([`SMALL_PRODUCT`]) and the
/// operands are laid out for them, else by faer (single-threaded). The hand
/// loops allocate nothing: with column-major `lhs` and `dst`,
/// `dst_j += lhs_p (alpha rhs_pj)` column by column (vectorised over rows);
/// with a row-major `lhs` (a transposed view) and a column-major `rhs`, dot
/// products of contiguous slices. (Plain `a * b + c`, not `mul_add`: this
/// is also compiled outside [`crate::simd::dispatch`], where `mul_add` is a library
/// call.) Inlined, so that inside a dispatched kernel the loops are compiled
/// for the dispatched instruction set.
#[inline(always)]
pub fn matmul_small(
    dst: faer::MatMut<'_, f64>,
    accumulate: bool,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
) {
    let (m, k, n) = (lhs.nrows(), lhs.ncols(), rhs.ncols());
    if m * n * k <= SMALL_PRODUCT && m > 0 && n > 0 && k > 0 {
        let lhs_cols = (0..k).all(|p| lhs.col(p).try_as_col_major().is_some());
        let dst_cols = (0..n).all(|j| dst.as_ref().col(j).try_as_col_major().is_some());
        if lhs_cols && dst_cols {
            axpy_product(dst, accumulate, lhs, rhs, alpha);
            return;
        }
        let lhs_rows = (0..m).all(|i| lhs.row(i).transpose().try_as_col_major().is_some());
        let rhs_cols = (0..n).all(|j| rhs.col(j).try_as_col_major().is_some());
        if lhs_rows && rhs_cols {
            dot_product(dst, accumulate, lhs, rhs, alpha);
            return;
        }
    }
    faer::linalg::matmul::matmul(
        dst,
        if accumulate {
            faer::Accum::Add
        } else {
            faer::Accum::Replace
        },
        lhs,
        rhs,
        alpha,
        faer::Par::Seq,
    );
}

/// The axpy form of [`matmul_small`]; the caller checked that every column
/// of `lhs` and `dst` is contiguous.
#[inline(always)]
fn axpy_product(
    mut dst: faer::MatMut<'_, f64>,
    accumulate: bool,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
) {
    for j in 0..rhs.ncols() {
        let Some(dcol) = dst.as_mut().col_mut(j).try_as_col_major_mut() else {
            continue;
        };
        let dcol = dcol.as_slice_mut();
        if !accumulate {
            dcol.fill(0.0);
        }
        // Four columns of `lhs` per pass over `dcol` (a quarter of its
        // loads and stores), each entry still summed in the order of `p`.
        let k = lhs.ncols();
        let mut p = 0;
        while p + 4 <= k {
            let (Some(l0), Some(l1), Some(l2), Some(l3)) = (
                lhs.col(p).try_as_col_major(),
                lhs.col(p + 1).try_as_col_major(),
                lhs.col(p + 2).try_as_col_major(),
                lhs.col(p + 3).try_as_col_major(),
            ) else {
                p += 4;
                continue;
            };
            let (b0, b1, b2, b3) = (
                alpha * rhs[(p, j)],
                alpha * rhs[(p + 1, j)],
                alpha * rhs[(p + 2, j)],
                alpha * rhs[(p + 3, j)],
            );
            let (l0, l1, l2, l3) = (l0.as_slice(), l1.as_slice(), l2.as_slice(), l3.as_slice());
            for ((((x, a0), a1), a2), a3) in dcol.iter_mut().zip(l0).zip(l1).zip(l2).zip(l3) {
                let mut v = *x;
                v += a0 * b0;
                v += a1 * b1;
                v += a2 * b2;
                v += a3 * b3;
                *x = v;
            }
            p += 4;
        }
        // The last k mod 4 columns in one pass too (k = D = 3 is common).
        if k - p == 3 {
            if let (Some(l0), Some(l1), Some(l2)) = (
                lhs.col(p).try_as_col_major(),
                lhs.col(p + 1).try_as_col_major(),
                lhs.col(p + 2).try_as_col_major(),
            ) {
                let (b0, b1, b2) = (
                    alpha * rhs[(p, j)],
                    alpha * rhs[(p + 1, j)],
                    alpha * rhs[(p + 2, j)],
                );
                let (l0, l1, l2) = (l0.as_slice(), l1.as_slice(), l2.as_slice());
                for (((x, a0), a1), a2) in dcol.iter_mut().zip(l0).zip(l1).zip(l2) {
                    let mut v = *x;
                    v += a0 * b0;
                    v += a1 * b1;
                    v += a2 * b2;
                    *x = v;
                }
                p = k;
            }
        } else if k - p == 2 {
            if let (Some(l0), Some(l1)) = (
                lhs.col(p).try_as_col_major(),
                lhs.col(p + 1).try_as_col_major(),
            ) {
                let (b0, b1) = (alpha * rhs[(p, j)], alpha * rhs[(p + 1, j)]);
                let (l0, l1) = (l0.as_slice(), l1.as_slice());
                for ((x, a0), a1) in dcol.iter_mut().zip(l0).zip(l1) {
                    let mut v = *x;
                    v += a0 * b0;
                    v += a1 * b1;
                    *x = v;
                }
                p = k;
            }
        }
        for p in p..k {
            let b = alpha * rhs[(p, j)];
            let Some(lcol) = lhs.col(p).try_as_col_major() else {
                continue;
            };
            for (x, l) in dcol.iter_mut().zip(lcol.as_slice()) {
                *x += l * b;
            }
        }
    }
}

/// The dot form of [`matmul_small`]; the caller checked that every row of
/// `lhs` and every column of `rhs` is contiguous.
#[inline(always)]
fn dot_product(
    mut dst: faer::MatMut<'_, f64>,
    accumulate: bool,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
) {
    for j in 0..rhs.ncols() {
        let Some(rcol) = rhs.col(j).try_as_col_major() else {
            continue;
        };
        let rcol = rcol.as_slice();
        for i in 0..lhs.nrows() {
            let Some(lrow) = lhs.row(i).transpose().try_as_col_major() else {
                continue;
            };
            let v = alpha * dot(lrow.as_slice(), rcol);
            let d = &mut dst[(i, j)];
            *d = if accumulate { *d + v } else { v };
        }
    }
}

/// `Σ a_i b_i` with four accumulators (so that the loop vectorises).
#[inline(always)]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0_f64; 4];
    let ca = a.chunks_exact(4);
    let cb = b.chunks_exact(4);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = (acc[0] + acc[2]) + (acc[1] + acc[3]);
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

#[cfg(test)]
mod small_product_tests {
    use super::matmul_small;
    use faer::Mat;

    #[test]
    fn matmul_small_matches_faer_for_every_layout() {
        let a = Mat::from_fn(7, 5, |i, j| (i as f64 + 1.0) * 0.3 - j as f64 * 0.7);
        let b = Mat::from_fn(5, 6, |i, j| (i * j) as f64 * 0.1 - 0.4);
        let c0 = Mat::from_fn(7, 6, |i, j| (i + 2 * j) as f64);
        for accumulate in [false, true] {
            for (lhs, rhs) in [
                (a.clone(), b.clone()),
                (a.transpose().to_owned().transpose().to_owned(), b.clone()),
            ] {
                let mut want = c0.clone();
                faer::linalg::matmul::matmul(
                    want.as_mut(),
                    if accumulate {
                        faer::Accum::Add
                    } else {
                        faer::Accum::Replace
                    },
                    lhs.as_ref(),
                    rhs.as_ref(),
                    1.5,
                    faer::Par::Seq,
                );
                let mut got = c0.clone();
                matmul_small(got.as_mut(), accumulate, lhs.as_ref(), rhs.as_ref(), 1.5);
                assert!((&got - &want).norm_max() <= 1e-13 * want.norm_max());
                // Row-major lhs (a transposed view): the dot form.
                let at = lhs.transpose().to_owned();
                let mut got = c0.clone();
                matmul_small(got.as_mut(), accumulate, at.transpose(), rhs.as_ref(), 1.5);
                assert!((&got - &want).norm_max() <= 1e-13 * want.norm_max());
                // Transposed dst: faer.
                let mut gt = c0.transpose().to_owned();
                matmul_small(
                    gt.as_mut().transpose_mut(),
                    accumulate,
                    lhs.as_ref(),
                    rhs.as_ref(),
                    1.5,
                );
                assert!((&gt.transpose().to_owned() - &want).norm_max() <= 1e-13 * want.norm_max());
            }
        }
    }
}

/// Below this, `exp` is under the smallest normal double; [`exp_slice`]
/// returns 0 there (the subnormal range holds no value that changes a GP sum).
pub(crate) const EXP_MIN_ARG: f64 = -708.39;
/// Above this, `exp` overflows.
pub(crate) const EXP_MAX_ARG: f64 = 709.78;

/// `ln 2` split for the reduction `r = x - n ln 2` of [`exp_fast`],
/// [`exp_fma`] and the AVX-512 kernel's `exp`: a high part exact in a few
/// bits and the rest.
pub(crate) const EXP_LN2_HI: f64 = 6.931_471_803_691_238e-1;
pub(crate) const EXP_LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
/// 1.5 * 2^52: adding it rounds to an integer held in the low mantissa bits.
pub(crate) const EXP_SHIFT: f64 = 6_755_399_441_055_744.0;
/// `1/k!` for k = 17 down to 0: the Taylor coefficients of `exp`
/// (degree 12, [`EXP_POLY`]) and of `expm1(x) / x` (degree 16,
/// [`EXPM1_POLY`]), highest first, for Horner's rule.
const INV_FACTORIALS: [f64; 18] = [
    1.0 / 355_687_428_096_000.0,
    1.0 / 20_922_789_888_000.0,
    1.0 / 1_307_674_368_000.0,
    1.0 / 87_178_291_200.0,
    1.0 / 6_227_020_800.0,
    1.0 / 479_001_600.0,
    1.0 / 39_916_800.0,
    1.0 / 3_628_800.0,
    1.0 / 362_880.0,
    1.0 / 40_320.0,
    1.0 / 5_040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
    1.0,
    1.0,
];

/// `N` consecutive entries of [`INV_FACTORIALS`] from `start`.
const fn inv_factorials<const N: usize>(start: usize) -> [f64; N] {
    let mut out = [0.0; N];
    let mut i = 0;
    while i < N {
        out[i] = INV_FACTORIALS[start + i];
        i += 1;
    }
    out
}

/// The Taylor polynomial of `exp` of degree 12 on |r| <= ln2/2 (truncation
/// < 2e-16 relative), `1/12!` down to `1/0!`.
pub(crate) const EXP_POLY: [f64; 13] = inv_factorials(5);

/// `exp(x)` to within two ulp of the correctly rounded result, written so
/// that loops over it vectorise (no libm call, no branch on the hot path).
/// Arguments below -708.39 give 0, above 709.78 give +∞, NaN gives NaN.
///
/// glibc's `exp` takes a slow path for arguments that underflow, which kernel
/// matrices between distant points are full of; this keeps those at full speed.
#[inline(always)]
pub fn exp_fast(x: f64) -> f64 {
    let xc = x.clamp(EXP_MIN_ARG, EXP_MAX_ARG);
    let t = xc * std::f64::consts::LOG2_E + EXP_SHIFT;
    let n = t - EXP_SHIFT;
    let r = (xc - n * EXP_LN2_HI) - n * EXP_LN2_LO;
    let mut p = EXP_POLY[0];
    for &c in &EXP_POLY[1..] {
        p = p * r + c;
    }
    exp_scale(x, t, EXP_SHIFT, p)
}

/// The common end of [`exp_fast`] and [`exp_fma`]: `p · 2^n` with `n` read
/// from the low bits of `t = x log2(e) + shift`, and the out-of-range and
/// NaN cases of `x`.
#[inline(always)]
fn exp_scale(x: f64, t: f64, shift: f64, p: f64) -> f64 {
    // 2^n from the integer in t's low bits; n is in [-1022, 1024].
    let ni = (t.to_bits() as i64).wrapping_sub(shift.to_bits() as i64);
    let scale = f64::from_bits(((ni + 1023) as u64) << 52);
    let v = if ni > 1023 {
        // n = 1024 only near the overflow threshold: 2^1023 * 2p.
        f64::from_bits(2046_u64 << 52) * (2.0 * p)
    } else {
        p * scale
    };
    let v = if x < EXP_MIN_ARG { 0.0 } else { v };
    let v = if x > EXP_MAX_ARG { f64::INFINITY } else { v };
    if x.is_nan() {
        x
    } else {
        v
    }
}

/// [`exp_fast`] with the polynomial and the reduction in fused multiply-adds
/// (`f64::mul_add`): for loops compiled with FMA enabled (inside a
/// [`crate::simd::dispatch`]), where it halves the latency of the Horner chain
/// and vectorises as `exp_fast` does. Without hardware FMA, `mul_add` is a
/// (correct, slow) library call. Same accuracy (within two ulp; the FMA
/// rounds less).
#[inline(always)]
pub fn exp_fma(x: f64) -> f64 {
    let xc = x.clamp(EXP_MIN_ARG, EXP_MAX_ARG);
    let t = xc.mul_add(std::f64::consts::LOG2_E, EXP_SHIFT);
    let n = t - EXP_SHIFT;
    let r = (-n).mul_add(EXP_LN2_LO, (-n).mul_add(EXP_LN2_HI, xc));
    let mut p = EXP_POLY[0];
    for &c in &EXP_POLY[1..] {
        p = p.mul_add(r, c);
    }
    exp_scale(x, t, EXP_SHIFT, p)
}

/// `expm1(x) = eˣ - 1`, accurate near 0 (within three ulp of libm's
/// `exp_m1` where measured), written, like [`exp_fast`], so that loops over
/// it vectorise: for `|x| < 0.7` the Taylor series `x Σ_{k≤16} xᵏ/(k+1)!`
/// (truncation below 1e-19 relative), beyond it `exp_fast(x) - 1`, which
/// has little cancellation there (`|eˣ - 1|` is at least 0.5).
#[inline(always)]
pub fn expm1_fast(x: f64) -> f64 {
    let mut p = EXPM1_POLY[0];
    for &c in &EXPM1_POLY[1..] {
        p = p * x + c;
    }
    let small = x * p;
    let large = exp_fast(x) - 1.0;
    if x.abs() < 0.7 {
        small
    } else {
        large
    }
}

/// `1/(k+1)!` for k = 16 down to 0 (`1/17!` to `1/1!`), for
/// [`expm1_fast`]'s Horner rule.
const EXPM1_POLY: [f64; 17] = inv_factorials(0);

/// Replace every entry of `xs` by its exponential ([`exp_fast`]).
#[inline]
pub fn exp_slice(xs: &mut [f64]) {
    for x in xs.iter_mut() {
        *x = exp_fast(*x);
    }
}

#[cfg(test)]
mod exp_tests {
    use super::exp_fast;

    #[test]
    fn exp_fast_is_within_two_ulp_of_libm() {
        let mut worst = 0.0_f64;
        let mut x = -708.0;
        while x < 709.0 {
            for dx in [0.0, 1e-9, 0.123_456_789, 0.5, std::f64::consts::LN_2] {
                let v = x + dx;
                let (a, b) = (exp_fast(v), v.exp());
                let ulp = f64::EPSILON * b;
                worst = worst.max((a - b).abs() / ulp);
            }
            x += 0.731;
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
        for v in [-1e-300, 0.0, 1e-300, 1e-12, -1e-12, 1.0, -1.0] {
            assert!((exp_fast(v) - v.exp()).abs() <= 2.0 * f64::EPSILON * v.exp());
        }
    }

    #[test]
    fn expm1_fast_is_within_three_ulp_of_libm() {
        let mut worst = 0.0_f64;
        let mut check = |v: f64| {
            let (a, b) = (super::expm1_fast(v), v.exp_m1());
            worst = worst.max((a - b).abs() / (f64::EPSILON * b.abs()));
        };
        // Near 0 (both sides of the switch at 0.7) on a fine grid, tiny
        // arguments, and the whole range of exp.
        let mut x = -1.5;
        while x < 1.5 {
            check(x);
            x += 0.000_731;
        }
        for k in 1..300 {
            check(10f64.powi(-k));
            check(-(10f64.powi(-k)));
        }
        let mut x = -708.0;
        while x < 709.0 {
            check(x + 0.123_456_789);
            x += 0.731;
        }
        assert!(worst <= 3.0, "worst error {worst} ulp");
        assert_eq!(super::expm1_fast(0.0), 0.0);
        assert_eq!(super::expm1_fast(-800.0), -1.0);
        assert_eq!(super::expm1_fast(710.0), f64::INFINITY);
        assert!(super::expm1_fast(f64::NAN).is_nan());
    }

    #[test]
    fn exp_fma_is_within_two_ulp_of_libm() {
        let mut worst = 0.0_f64;
        let mut x = -708.0;
        while x < 709.0 {
            for dx in [0.0, 1e-9, 0.123_456_789, 0.5, std::f64::consts::LN_2] {
                let v = x + dx;
                let (a, b) = (super::exp_fma(v), v.exp());
                worst = worst.max((a - b).abs() / (f64::EPSILON * b));
            }
            x += 0.731;
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
        assert_eq!(super::exp_fma(-800.0), 0.0);
        assert_eq!(super::exp_fma(710.0), f64::INFINITY);
        assert!(super::exp_fma(f64::NAN).is_nan());
    }

    #[test]
    fn exp_fast_edges() {
        assert_eq!(exp_fast(-800.0), 0.0);
        assert_eq!(exp_fast(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp_fast(710.0), f64::INFINITY);
        assert!(exp_fast(f64::NAN).is_nan());
        assert!((exp_fast(709.7) - 709.7_f64.exp()).abs() <= 2.0 * f64::EPSILON * 709.7_f64.exp());
    }
}
