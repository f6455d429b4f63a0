//! The noise-free integration kernel: one control period of Eq. 17 with
//! Karnopp friction, semi-implicit Euler and inelastic stops.

use serde::{Deserialize, Serialize};

use crate::config::ValveConfig;

/// Valve state: opening angle and angular velocity.
///
/// Used both for the true state and for the (noisy) observation; the
/// learner's vector layout is [`ValveState::to_array`], `[α, ω]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValveState {
    /// Opening angle α in degrees (0 = closed).
    pub alpha_deg: f64,
    /// Angular velocity ω in degrees per second.
    pub omega_deg_per_s: f64,
}

impl ValveState {
    /// A state from its two components.
    pub fn new(alpha_deg: f64, omega_deg_per_s: f64) -> Self {
        Self {
            alpha_deg,
            omega_deg_per_s,
        }
    }

    /// `[α in deg, ω in deg/s]`.
    pub fn to_array(self) -> [f64; 2] {
        [self.alpha_deg, self.omega_deg_per_s]
    }
}

/// Advances `state` by one control period `config.dt_secs` under a voltage
/// `u_volts` and an extra torque `torque_deg_per_s2`, both held constant.
///
/// The voltage is used as given (clipping is the caller's job, see
/// [`crate::Valve::step`]). Deterministic and allocation-free; the config
/// must be validated.
///
/// Per sub-step of length `h = dt / n` (`n` from
/// [`ValveConfig::substeps_per_step`]), with
/// `τ_ext = −Ks·α + Cs + Kj/R·u + torque`:
///
/// 1. If ω = 0 and |τ_ext| ≤ Kf the valve sticks: nothing changes.
/// 2. If ω = 0 and |τ_ext| > Kf it breaks away: ω ← h·(τ_ext − Kf·sgn τ_ext).
/// 3. If ω ≠ 0: ω' = ω + h·(τ_ext − Kd·ω − Kf·sgn ω); if ω' has the
///    opposite sign of ω or is zero the valve stops, ω ← 0, and stiction is
///    tested again at the next sub-step; otherwise ω ← ω'.
/// 4. α ← α + h·ω (semi-implicit: the new ω).
/// 5. Stops: if α ≤ α_min, α ← α_min and ω ← max(ω, 0); if α ≥ α_max,
///    α ← α_max and ω ← min(ω, 0) (inelastic).
pub fn advance(
    config: &ValveConfig,
    state: ValveState,
    u_volts: f64,
    torque_deg_per_s2: f64,
) -> ValveState {
    let n = config.substeps_per_step();
    let h = config.dt_secs / n as f64;
    let drive = config.cs + config.drive_gain() * u_volts + torque_deg_per_s2;
    let (ks, kd, kf) = (config.ks, config.kd, config.kf);
    let (lo, hi) = (config.alpha_min_deg, config.alpha_max_deg);

    let mut alpha = state.alpha_deg;
    let mut omega = state.omega_deg_per_s;
    for _ in 0..n {
        let tau_ext = drive - ks * alpha;
        if omega == 0.0 {
            if tau_ext.abs() <= kf {
                continue; // stuck: dω/dt = 0 and ω = 0
            }
            omega = h * (tau_ext - kf * tau_ext.signum());
        } else {
            let next = omega + h * (tau_ext - kd * omega - kf * omega.signum());
            // A sign change (or an exact zero) inside the sub-step means the
            // valve came to rest within it; friction may then hold it.
            omega = if next * omega > 0.0 { next } else { 0.0 };
        }
        alpha += h * omega;
        if alpha <= lo {
            alpha = lo;
            if omega < 0.0 {
                omega = 0.0;
            }
        } else if alpha >= hi {
            alpha = hi;
            if omega > 0.0 {
                omega = 0.0;
            }
        }
    }
    ValveState {
        alpha_deg: alpha,
        omega_deg_per_s: omega,
    }
}
