//! Shape and finiteness checks of the propagation, shared by the forward
//! mode ([`super::Propagator::value`]) and the reverse sweep
//! ([`crate::adjoint`]).

use faer::MatRef;

use super::PropagateError;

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
