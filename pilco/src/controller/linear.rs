//! The affine controller `u = W x + b` (PILCO's `conlin`).
//!
//! At `x ~ N(m, s)`: `M = W m + b`, `S = W s Wᵀ`, `C = s^-1 Cov[x, u] = Wᵀ`
//! (exact, and defined for singular `s`). The parameter vector is
//! `p = [b; vec(W)]` (PILCO's alphabetical field order, `vec` column-major),
//! `P = F + F D`, so `W_ak` is `p[F + a + F k]`.

use faer::{Mat, MatRef};

use super::{
    wrong_tape, Controller, ControllerDerivatives, ControllerError, ControllerMoments,
    ControllerTape, TapeKind,
};
use crate::linalg::{symmetrise, vec_index};

/// `u = W x + b` with `W` F x D.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearController {
    weights: Mat<f64>,
    bias: Vec<f64>,
}

/// Check a Gaussian state `N(m, s)` of dimension `d`: shapes and finiteness.
pub(super) fn check_state(d: usize, m: &[f64], s: MatRef<'_, f64>) -> Result<(), ControllerError> {
    if m.len() != d || s.nrows() != d || s.ncols() != d {
        return Err(ControllerError::Dimension(format!(
            "state of mean length {} and covariance {}x{} for D = {d}",
            m.len(),
            s.nrows(),
            s.ncols()
        )));
    }
    if let Some(i) = m.iter().position(|v| !v.is_finite()) {
        return Err(ControllerError::NonFinite(format!("state mean at {i}")));
    }
    for j in 0..d {
        for i in 0..d {
            if !s[(i, j)].is_finite() {
                return Err(ControllerError::NonFinite(format!(
                    "state covariance at ({i}, {j})"
                )));
            }
        }
    }
    Ok(())
}

/// Check a parameter vector: length and finiteness.
pub(super) fn check_params(expected: usize, p: &[f64]) -> Result<(), ControllerError> {
    if p.len() != expected {
        return Err(ControllerError::Dimension(format!(
            "{} parameters, expected {expected}",
            p.len()
        )));
    }
    if let Some(i) = p.iter().position(|v| !v.is_finite()) {
        return Err(ControllerError::NonFinite(format!("parameter {i}")));
    }
    Ok(())
}

impl LinearController {
    /// A controller with weights `W` (F x D, F, D >= 1) and bias `b` (F).
    pub fn new(weights: Mat<f64>, bias: Vec<f64>) -> Result<Self, ControllerError> {
        let (f, d) = (weights.nrows(), weights.ncols());
        if f == 0 || d == 0 {
            return Err(ControllerError::Dimension(format!(
                "weights are {f}x{d}; need at least one action and one state dimension"
            )));
        }
        if bias.len() != f {
            return Err(ControllerError::Dimension(format!(
                "bias of length {} for {f} actions",
                bias.len()
            )));
        }
        let mut p = bias.clone();
        p.extend((0..f * d).map(|k| weights[(k % f, k / f)]));
        check_params(f + f * d, &p)?;
        Ok(Self { weights, bias })
    }

    /// The zero controller (`W = 0`, `b = 0`) for `d` states and `f` actions.
    pub fn zeros(d: usize, f: usize) -> Result<Self, ControllerError> {
        Self::new(Mat::zeros(f, d), vec![0.0; f])
    }

    /// Weights `W` (F x D).
    pub fn weights(&self) -> &Mat<f64> {
        &self.weights
    }

    /// Bias `b` (F).
    pub fn bias(&self) -> &[f64] {
        &self.bias
    }
}

impl Controller for LinearController {
    fn state_dim(&self) -> usize {
        self.weights.ncols()
    }

    fn action_dim(&self) -> usize {
        self.weights.nrows()
    }

    fn num_params(&self) -> usize {
        let f = self.action_dim();
        f + f * self.state_dim()
    }

    fn params(&self) -> Vec<f64> {
        let f = self.action_dim();
        let mut p = self.bias.clone();
        p.extend((0..f * self.state_dim()).map(|k| self.weights[(k % f, k / f)]));
        p
    }

    fn set_params(&mut self, p: &[f64]) -> Result<(), ControllerError> {
        check_params(self.num_params(), p)?;
        let f = self.action_dim();
        self.bias.copy_from_slice(&p[..f]);
        for (k, v) in p[f..].iter().enumerate() {
            self.weights[(k % f, k / f)] = *v;
        }
        Ok(())
    }

    fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        let d = self.state_dim();
        if x.len() != d {
            return Err(ControllerError::Dimension(format!(
                "state of length {} for D = {d}",
                x.len()
            )));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(ControllerError::NonFinite(format!("state at {i}")));
        }
        Ok((0..self.action_dim())
            .map(|a| self.bias[a] + (0..d).map(|k| self.weights[(a, k)] * x[k]).sum::<f64>())
            .collect())
    }

    fn moments(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
        derivatives: bool,
    ) -> Result<ControllerMoments, ControllerError> {
        let (d, f) = (self.state_dim(), self.action_dim());
        check_state(d, m, s)?;
        let w = &self.weights;
        let mean = self.action(m)?;
        // Z = s Wᵀ (D x F); S = W Z.
        let z = s * w.transpose();
        let mut cov = w * &z;
        symmetrise(&mut cov);
        let c = w.transpose().to_owned();

        let derivs = derivatives.then(|| {
            let np = self.num_params();
            let dm_dm = w.clone();
            let ds_dm = Mat::zeros(f * f, d);
            let dc_dm = Mat::zeros(d * f, d);
            let dm_ds = Mat::zeros(f, d * d);
            // d S_ab / d s along (E_kl + E_lk)/2: (W_ak W_bl + W_al W_bk)/2.
            let ds_ds = Mat::from_fn(f * f, d * d, |ab, kl| {
                let (a, b) = (ab % f, ab / f);
                let (k, l) = (kl % d, kl / d);
                0.5 * (w[(a, k)] * w[(b, l)] + w[(a, l)] * w[(b, k)])
            });
            let dc_ds = Mat::zeros(d * f, d * d);
            let mut dm_dp = Mat::zeros(f, np);
            let mut ds_dp = Mat::zeros(f * f, np);
            let mut dc_dp = Mat::zeros(d * f, np);
            for a in 0..f {
                dm_dp[(a, a)] = 1.0;
            }
            for k in 0..d {
                for c in 0..f {
                    let col = f + vec_index(c, k, f);
                    dm_dp[(c, col)] = m[k];
                    // dS_ab/dW_ck = δ_ac Z_kb + δ_bc Z_ka.
                    for b in 0..f {
                        ds_dp[(vec_index(c, b, f), col)] += z[(k, b)];
                        ds_dp[(vec_index(b, c, f), col)] += z[(k, b)];
                    }
                    // C = Wᵀ: C_kc = W_ck.
                    dc_dp[(vec_index(k, c, d), col)] = 1.0;
                }
            }
            ControllerDerivatives {
                dm_dm,
                ds_dm,
                dc_dm,
                dm_ds,
                ds_ds,
                dc_ds,
                dm_dp,
                ds_dp,
                dc_dp,
            }
        });
        Ok(ControllerMoments {
            mean,
            cov,
            c,
            derivs,
        })
    }
    fn moments_for_adjoint(
        &self,
        m: &[f64],
        s: MatRef<'_, f64>,
    ) -> Result<(ControllerMoments, ControllerTape), ControllerError> {
        let mo = self.moments(m, s, false)?;
        let tape = ControllerTape(TapeKind::Linear {
            m: m.to_vec(),
            s: s.to_owned(),
        });
        Ok((mo, tape))
    }

    /// `m̄ = Wᵀ M̄`, `s̄ = Wᵀ Ŝ W`, `b̄ = M̄`, `W̄ = M̄ mᵀ + 2 Ŝ W s + C̄ᵀ`
    /// with `Ŝ = sym(S̄)`.
    fn vjp(
        &self,
        tape: &ControllerTape,
        m_bar: &[f64],
        s_bar: MatRef<'_, f64>,
        c_bar: MatRef<'_, f64>,
        grad: &mut [f64],
    ) -> Result<(Vec<f64>, Mat<f64>), ControllerError> {
        let TapeKind::Linear { m, s } = &tape.0 else {
            return Err(wrong_tape("a linear controller's"));
        };
        let (d, f) = (self.state_dim(), self.action_dim());
        if m.len() != d
            || m_bar.len() != f
            || s_bar.nrows() != f
            || s_bar.ncols() != f
            || c_bar.nrows() != d
            || c_bar.ncols() != f
            || grad.len() != self.num_params()
        {
            return Err(ControllerError::Dimension(
                "adjoints of the wrong shape for the linear controller".into(),
            ));
        }
        let w = &self.weights;
        let sh = Mat::from_fn(f, f, |a, b| 0.5 * (s_bar[(a, b)] + s_bar[(b, a)]));
        let shw = &sh * w; // F x D
        let mu: Vec<f64> = (0..d)
            .map(|k| (0..f).map(|a| w[(a, k)] * m_bar[a]).sum())
            .collect();
        let mut sig = w.transpose() * &shw;
        symmetrise(&mut sig);
        let shws = &shw * s; // F x D
        for a in 0..f {
            grad[a] += m_bar[a];
        }
        for k in 0..d {
            for a in 0..f {
                grad[f + vec_index(a, k, f)] +=
                    m_bar[a] * m[k] + 2.0 * shws[(a, k)] + c_bar[(k, a)];
            }
        }
        Ok((mu, sig))
    }
}
