//! The task: saturating cost and success criterion.

use crate::config::{CostConfig, SuccessConfig};
use crate::dynamics::ValveState;
use crate::error::{ConfigError, ValveError};

/// Saturating cost `c(s) = 1 − exp(−½ (s−g)ᵀ W (s−g))` in [0, 1), with the
/// goal `g` and diagonal `W` of `config` (default g = (90°, 0), W =
/// diag(1/10², 0)). A non-finite state gives NaN.
pub fn cost(config: &CostConfig, state: ValveState) -> f64 {
    let da = state.alpha_deg - config.goal_alpha_deg;
    let dw = state.omega_deg_per_s - config.goal_omega_deg_per_s;
    let quad = config.w_alpha_per_deg2 * da * da + config.w_omega_secs2_per_deg2 * dw * dw;
    // 1 − e^{−x} without cancellation near the goal.
    -(-0.5 * quad).exp_m1()
}

/// Outcome of [`success`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuccessReport {
    /// Mean |α − target| over the window, degrees.
    pub mean_abs_error_deg: f64,
    /// `mean_abs_error_deg < tolerance_deg`.
    pub success: bool,
}

/// Success criterion: the mean of |α − target| over the last
/// `config.window_steps` entries of `alphas_deg` (a trajectory of angles,
/// start state first) is below `config.tolerance_deg`. Default: last 5
/// states within 3° of 90° on average.
///
/// Errors if the window is empty, the trajectory is shorter than the window
/// or the window holds a non-finite angle.
pub fn success(config: &SuccessConfig, alphas_deg: &[f64]) -> Result<SuccessReport, ValveError> {
    let n = config.window_steps;
    if n == 0 {
        return Err(ConfigError::OutOfRange {
            field: "success.window_steps",
            value: 0.0,
            requirement: "must be at least 1",
        }
        .into());
    }
    if alphas_deg.len() < n {
        return Err(ValveError::TrajectoryTooShort {
            needed: n,
            got: alphas_deg.len(),
        });
    }
    let start = alphas_deg.len() - n;
    let mut total = 0.0;
    for (offset, &a) in alphas_deg[start..].iter().enumerate() {
        if !a.is_finite() {
            return Err(ValveError::NonFiniteTrajectory {
                index: start + offset,
                value: a,
            });
        }
        total += (a - config.target_alpha_deg).abs();
    }
    let mean_abs_error_deg = total / n as f64;
    Ok(SuccessReport {
        mean_abs_error_deg,
        success: mean_abs_error_deg < config.tolerance_deg,
    })
}
