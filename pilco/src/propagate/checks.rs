//! Shape and finiteness checks of the propagation, shared by the forward
//! mode ([`super::Propagator::value`]) and the reverse sweep
//! ([`crate::adjoint`]), so that both reject the same inputs with the same
//! messages.

use faer::{ColRef, MatRef};

use super::{Horizon, PropagateError};
use crate::cost::{Cost, CostMoments};
use crate::gp::GaussianInput;

/// `m` is `rows x cols` (`what`: the block, `name`: the matrix, for the message).
pub(crate) fn check_shape(
    what: &str,
    name: &str,
    m: MatRef<'_, f64>,
    rows: usize,
    cols: usize,
) -> Result<(), PropagateError> {
    if m.nrows() != rows || m.ncols() != cols {
        return Err(PropagateError::Dimension(format!(
            "{what}: {name} is {}x{}, expected {rows}x{cols}",
            m.nrows(),
            m.ncols()
        )));
    }
    Ok(())
}

/// Every entry of `m` is finite.
pub(crate) fn check_finite_mat(
    what: &str,
    name: &str,
    m: MatRef<'_, f64>,
) -> Result<(), PropagateError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(PropagateError::NonFinite(format!(
                    "{what}: {name}[{i}, {j}] = {}",
                    m[(i, j)]
                )));
            }
        }
    }
    Ok(())
}

/// A state distribution `N(m, s)` of dimension `d`: shapes, and finite.
pub(crate) fn check_state(d: usize, m: &[f64], s: MatRef<'_, f64>) -> Result<(), PropagateError> {
    if m.len() != d || s.nrows() != d || s.ncols() != d {
        return Err(PropagateError::Dimension(format!(
            "state distribution of mean length {} and covariance {}x{} for D = {d}",
            m.len(),
            s.nrows(),
            s.ncols()
        )));
    }
    if let Some(i) = m.iter().position(|v| !v.is_finite()) {
        return Err(PropagateError::NonFinite(format!(
            "state mean[{i}] = {}",
            m[i]
        )));
    }
    check_finite_mat("state", "covariance", s)
}

/// A moment-matched block `y = g(z_I)` as the joint Gaussian takes it: its
/// mean, its covariance and `C = S_II⁻¹ Cov[z_I, y]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BlockMoments<'a> {
    /// What the block is, for messages ("controller", ...).
    pub(crate) what: &'a str,
    /// `E[y]` (`nk`).
    pub(crate) mean: &'a [f64],
    /// `Cov[y]` (`nk x nk`).
    pub(crate) cov: MatRef<'a, f64>,
    /// `C` (`ni x nk`).
    pub(crate) c: MatRef<'a, f64>,
}

/// `block`, read at `ni` entries of the joint, fits a joint of size `cap`
/// at `offset`, has a `nk x nk` covariance and an `ni x nk` `C`, and all of
/// it is finite.
pub(crate) fn check_block(
    block: &BlockMoments<'_>,
    ni: usize,
    offset: usize,
    cap: usize,
) -> Result<(), PropagateError> {
    let BlockMoments { what, mean, cov, c } = *block;
    let nk = mean.len();
    if offset + nk > cap {
        return Err(PropagateError::Dimension(format!(
            "{what}: {nk} outputs do not fit the joint of size {cap} at {offset}"
        )));
    }
    check_shape(what, "covariance", cov, nk, nk)?;
    check_shape(what, "C", c, ni, nk)?;
    if let Some(b) = mean.iter().position(|v| !v.is_finite()) {
        return Err(PropagateError::NonFinite(format!(
            "{what}: mean[{b}] = {}",
            mean[b]
        )));
    }
    check_finite_mat(what, "covariance", cov)?;
    check_finite_mat(what, "C", c)
}

/// The forward Jacobians of a block with `ni` inputs and `nk` outputs with
/// respect to its input `(m, vec s)`, in the order
/// `[dM/dm, dM/ds, dS/dm, dS/ds, dC/dm, dC/ds]`: `nk x ni`, `nk x ni²`,
/// `nk² x ni`, `nk² x ni²`, `ni nk x ni`, `ni nk x ni²`.
pub(crate) fn check_block_jacobians(
    what: &str,
    ni: usize,
    nk: usize,
    jac: [MatRef<'_, f64>; 6],
) -> Result<(), PropagateError> {
    let [dm_dm, dm_ds, ds_dm, ds_ds, dc_dm, dc_ds] = jac;
    check_shape(what, "dM/dm", dm_dm, nk, ni)?;
    check_shape(what, "dM/ds", dm_ds, nk, ni * ni)?;
    check_shape(what, "dS/dm", ds_dm, nk * nk, ni)?;
    check_shape(what, "dS/ds", ds_ds, nk * nk, ni * ni)?;
    check_shape(what, "dC/dm", dc_dm, ni * nk, ni)?;
    check_shape(what, "dC/ds", dc_ds, ni * nk, ni * ni)
}

/// The parameter Jacobians `[dM/dp, dS/dp, dC/dp]` of a block with `ni`
/// inputs and `nk` outputs over `np` parameters: `nk x np`, `nk² x np`,
/// `ni nk x np`.
pub(crate) fn check_param_jacobians(
    what: &str,
    ni: usize,
    nk: usize,
    np: usize,
    jac: [MatRef<'_, f64>; 3],
) -> Result<(), PropagateError> {
    let [dm, ds, dc] = jac;
    check_shape(what, "dM/dp", dm, nk, np)?;
    check_shape(what, "dS/dp", ds, nk * nk, np)?;
    check_shape(what, "dC/dp", dc, ni * nk, np)
}

/// The objective's inputs: a valid horizon, a cost on the `d`-dimensional
/// state, a valid initial state.
pub(crate) fn check_objective(
    horizon: &Horizon,
    cost_dim: usize,
    d: usize,
    initial: &GaussianInput,
) -> Result<(), PropagateError> {
    horizon.validate()?;
    if cost_dim != d {
        return Err(PropagateError::Dimension(format!(
            "the cost is on {cost_dim} dimensions, the state has {d}"
        )));
    }
    check_state(d, &initial.mean, initial.cov.as_ref())
}

/// `E[c(x_t)]` at `x_t ~ N(m, s)` with its derivatives, checked finite;
/// errors are reported at step `t`.
pub(crate) fn expected_cost<C: Cost + ?Sized>(
    cost: &C,
    t: usize,
    m: &[f64],
    s: MatRef<'_, f64>,
) -> Result<CostMoments, PropagateError> {
    let cm = cost
        .expected(ColRef::from_slice(m), s)
        .map_err(|e| PropagateError::at(t, e.into()))?;
    if !cm.mean.is_finite() {
        return Err(PropagateError::at(
            t,
            PropagateError::NonFinite(format!("expected cost {}", cm.mean)),
        ));
    }
    Ok(cm)
}

/// Every entry of the gradient `dJ/dθ` is finite.
pub(crate) fn check_gradient(grad: &[f64]) -> Result<(), PropagateError> {
    if let Some(q) = grad.iter().position(|g| !g.is_finite()) {
        return Err(PropagateError::NonFinite(format!(
            "gradient entry {q} = {}",
            grad[q]
        )));
    }
    Ok(())
}
