//! The FITC algebra of one output, shared by the posterior (prediction) and
//! the negative log marginal likelihood (training).
//!
//! With inducing inputs `U` (M x D), training inputs `X` (n x D), residual
//! targets `r = y - m(X)`:
//!
//! ```text
//! K_mm = k(U, U) + ridge I = L Lᵀ,   K_mn = k(U, X),   V₀ = L⁻¹ K_mn
//! λ_i  = σ_f² - Σ_k V₀_ki² + σ_n²     (Λ = diag(λ): exact prior variance on X)
//! g_i  = sqrt(λ_i / σ_n²),   V_s = V₀ diag(1/g),   A_m A_mᵀ = σ_n² I + V_s V_sᵀ
//! Q_B  = K_mm + K_mn Λ⁻¹ K_nm = (L A_m)(L A_m)ᵀ / σ_n²
//! β    = Q_B⁻¹ K_mn Λ⁻¹ r,   iK = K_mm⁻¹ - Q_B⁻¹
//! ```
//!
//! which is PILCO MATLAB's route (`gp1d.m`, `fitc.m`, after Snelson's SPGP
//! code): every solve is with a triangular factor of a matrix whose
//! eigenvalues are bounded below (`K_mm` by the ridge, `A_m Aₘᵀ` by `σ_n²`),
//! never with the ill-conditioned `Q_B` itself.

use faer::linalg::matmul::triangular::{matmul as tri_matmul, BlockStructure};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatMut, MatRef, Par};

use crate::gp::GpError;
use crate::linalg::{exp_fast, Cholesky};

/// A matrix's rows as one row-major buffer (`a[i * D + c]`).
pub(crate) fn row_major(a: MatRef<'_, f64>) -> Vec<f64> {
    let (r, c) = (a.nrows(), a.ncols());
    let mut out = vec![0.0; r * c];
    for j in 0..c {
        for i in 0..r {
            out[i * c + j] = a[(i, j)];
        }
    }
    out
}

/// `σ_f² exp(-½ Σ_c (a_ic - b_jc)² / ℓ_c²)` for the rows of `a` (p x D)
/// and `b` (q x D), both row-major, as a p x q matrix.
pub(crate) fn cross_kernel(a: &[f64], b: &[f64], d: usize, inv_lsq: &[f64], sf2: f64) -> Mat<f64> {
    let p = a.len() / d.max(1);
    let q = b.len() / d.max(1);
    let mut k = Mat::<f64>::zeros(p, q);
    for j in 0..q {
        let bj = &b[j * d..(j + 1) * d];
        let col = k.col_as_slice_mut(j);
        for (i, out) in col.iter_mut().enumerate() {
            let ai = &a[i * d..(i + 1) * d];
            let mut s = 0.0;
            for c in 0..d {
                let t = ai[c] - bj[c];
                s += t * t * inv_lsq[c];
            }
            *out = sf2 * exp_fast(-0.5 * s);
        }
    }
    k
}

/// The FITC factorisation of one output (see the module doc).
pub(crate) struct FitcFactor {
    /// `K_mm` with the ridge (and any jitter the factorisation needed: `chol.jitter`).
    pub(crate) kmm: Mat<f64>,
    /// `L`.
    pub(crate) chol: Cholesky,
    /// `K_mn`.
    pub(crate) kmn: Mat<f64>,
    /// `V₀ = L⁻¹ K_mn`.
    pub(crate) v0: Mat<f64>,
    /// `λ` (n).
    pub(crate) lambda: Vec<f64>,
    /// `V_s diag(1/g) = V₀ diag(σ_n² / λ)` (M x n).
    pub(crate) vsg: Mat<f64>,
    /// `A_m` (lower).
    pub(crate) am: Mat<f64>,
    /// `(L A_m)⁻¹` (lower).
    pub(crate) iat: Mat<f64>,
    /// `β` (M).
    pub(crate) beta: Vec<f64>,
    /// `Σ log A_m,ii`.
    pub(crate) log_det_am: f64,
}

/// `dst = alpha · a b` for a product known to be symmetric: only its lower
/// triangle is multiplied out (half the flops of the full product), then
/// mirrored to the upper one.
pub(crate) fn lower_product(
    mut dst: MatMut<'_, f64>,
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    alpha: f64,
) {
    tri_matmul(
        dst.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        a,
        BlockStructure::Rectangular,
        b,
        BlockStructure::Rectangular,
        alpha,
        Par::Seq,
    );
    for j in 0..dst.ncols() {
        for i in 0..j {
            dst[(i, j)] = dst[(j, i)];
        }
    }
}

/// The product `a b` of two lower-triangular matrices (lower triangular).
fn lower_times_lower(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.nrows(), b.ncols());
    tri_matmul(
        out.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        a,
        BlockStructure::TriangularLower,
        b,
        BlockStructure::TriangularLower,
        1.0,
        Par::Seq,
    );
    out
}

/// The inverse of a lower-triangular matrix.
pub(crate) fn lower_inverse(l: MatRef<'_, f64>) -> Mat<f64> {
    let m = l.nrows();
    let mut inv = Mat::<f64>::identity(m, m);
    solve_lower_triangular_in_place(l, inv.as_mut(), Par::Seq);
    inv
}

/// The FITC factorisation of output `output` (for messages) with inducing
/// inputs `u` and training inputs `x` (row-major), squared inverse length
/// scales `inv_lsq`, `σ_f²`, `σ_n²`, `ridge` on `K_mm` and residual targets `r`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn factor(
    output: usize,
    u: &[f64],
    x: &[f64],
    d: usize,
    inv_lsq: &[f64],
    sf2: f64,
    sn2: f64,
    ridge: f64,
    r: &[f64],
) -> Result<FitcFactor, GpError> {
    let m = u.len() / d;
    let n = x.len() / d;
    let mut kmm = cross_kernel(u, u, d, inv_lsq, sf2);
    for i in 0..m {
        kmm[(i, i)] = sf2 + ridge;
    }
    let chol = Cholesky::new_jittered(
        kmm.as_ref(),
        &format!("inducing kernel matrix K_mm of output {output}"),
    )?;
    if chol.jitter != 0.0 {
        for i in 0..m {
            kmm[(i, i)] += chol.jitter;
        }
    }
    let kmn = cross_kernel(u, x, d, inv_lsq, sf2);
    let mut v0 = kmn.clone();
    solve_lower_triangular_in_place(chol.l.as_ref(), v0.as_mut(), Par::Seq);
    let mut lambda = vec![0.0; n];
    let mut vsg = v0.clone();
    for j in 0..n {
        let q: f64 = v0.col_as_slice(j).iter().map(|v| v * v).sum();
        // sf2 - q ≥ 0 exactly; a negative value is rounding.
        let lj = (sf2 - q).max(0.0) + sn2;
        if !(lj.is_finite() && lj > 0.0) {
            return Err(GpError::NonFinite(format!(
                "FITC diagonal Λ of output {output} at point {j}: {lj}"
            )));
        }
        lambda[j] = lj;
        for v in vsg.col_as_slice_mut(j) {
            *v *= sn2 / lj;
        }
    }
    // V_s V_sᵀ = V₀ diag(σ_n² / λ) V₀ᵀ = (V_s diag(1/g)) V₀ᵀ, lower triangle
    // (all the Cholesky factorisation reads).
    let mut a = Mat::<f64>::zeros(m, m);
    tri_matmul(
        a.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        vsg.as_ref(),
        BlockStructure::Rectangular,
        v0.transpose(),
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    for i in 0..m {
        a[(i, i)] += sn2;
    }
    let am = Cholesky::new_exact(
        a.as_ref(),
        &format!("FITC matrix σ_n² I + V Vᵀ of output {output}"),
    )?
    .l;
    let at = lower_times_lower(chol.l.as_ref(), am.as_ref());
    let iat = lower_inverse(at.as_ref());
    // β = iAtᵀ A_m⁻¹ V_s diag(1/g) r.
    let mut t = Mat::<f64>::zeros(m, 1);
    for j in 0..n {
        let rj = r[j];
        for (ti, v) in t.col_as_slice_mut(0).iter_mut().zip(vsg.col_as_slice(j)) {
            *ti += v * rj;
        }
    }
    solve_lower_triangular_in_place(am.as_ref(), t.as_mut(), Par::Seq);
    let b = iat.transpose() * &t;
    let beta = (0..m).map(|i| b[(i, 0)]).collect();
    let log_det_am = (0..m).map(|i| am[(i, i)].ln()).sum();
    Ok(FitcFactor {
        kmm,
        chol,
        kmn,
        v0,
        lambda,
        vsg,
        am,
        iat,
        beta,
        log_det_am,
    })
}

impl FitcFactor {
    /// `iK = K_mm⁻¹ - Q_B⁻¹ = K_mm⁻¹ - σ_n² iAtᵀ iAt` (symmetric).
    pub(crate) fn inv_k(&self, sn2: f64) -> Mat<f64> {
        let mut ik = self.chol.inverse();
        let qb_inv = self.iat.transpose() * &self.iat;
        let m = ik.nrows();
        for j in 0..m {
            for i in 0..m {
                ik[(i, j)] -= sn2 * qb_inv[(i, j)];
            }
        }
        crate::linalg::symmetrise(&mut ik);
        ik
    }

    /// `P = K_mm⁻¹ K_mn = L⁻ᵀ V₀`.
    pub(crate) fn kmm_inv_kmn(&self) -> Mat<f64> {
        let mut p = self.v0.clone();
        solve_upper_triangular_in_place(self.chol.l.transpose(), p.as_mut(), Par::Seq);
        p
    }

    /// `B = Q_B⁻¹ K_mn Λ⁻¹ = iAtᵀ A_m⁻¹ V_s diag(1/g)` (M x n; PILCO's "iK").
    pub(crate) fn qb_inv_kmn_lambda_inv(&self) -> Mat<f64> {
        let am_inv = lower_inverse(self.am.as_ref());
        let m = am_inv.nrows();
        let mut r = Mat::<f64>::zeros(m, m);
        tri_matmul(
            r.as_mut(),
            BlockStructure::Rectangular,
            Accum::Replace,
            self.iat.transpose(),
            BlockStructure::TriangularUpper,
            am_inv.as_ref(),
            BlockStructure::TriangularLower,
            1.0,
            Par::Seq,
        );
        &r * &self.vsg
    }
}
