//! Every constant of the valve model, as configuration.
//!
//! [`ValveConfig::default`] is the specification (`specs/simulators.md`
//! section 1). Missing fields in a serialised config take their defaults and
//! unknown fields are rejected, so a typo in an experiment file is an error,
//! not a silently ignored line.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Upper limit on internal sub-steps per control period, so a mistyped
/// `h_secs` cannot turn one step into hours of work.
pub const MAX_SUBSTEPS_PER_STEP: usize = 10_000_000;

/// Parameters of the throttle valve: dynamics, stops, action bounds, episode,
/// noise, cost and success criterion. Degrees and seconds throughout.
///
/// The torque-like quantities (`kf`, `cs`, `kj / r_ohm · u`) are angular
/// accelerations in deg/s²: the model of Eq. 17 has unit inertia.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValveConfig {
    /// Spring stiffness `Ks` in (deg/s²)/deg = 1/s². Default 1.5.
    pub ks: f64,
    /// Viscous damping `Kd` in 1/s. Default 3.
    pub kd: f64,
    /// Coulomb friction level `Kf` in deg/s² (also the stiction limit).
    /// Default 6.
    pub kf: f64,
    /// Spring preload `Cs` in deg/s². Default 20.
    pub cs: f64,
    /// Motor constant `Kj` in (deg/s²)/A. Default 50.
    pub kj: f64,
    /// Armature resistance `R` in ohm. Default 4. The drive is
    /// `Kj / R · u`, 12.5 (deg/s²)/V by default.
    pub r_ohm: f64,
    /// Control period Δt in seconds; the action is held over it. Default 0.2.
    pub dt_secs: f64,
    /// Internal integration step `h` in seconds. Default 1e-4. The integrator
    /// uses `n = ceil(dt_secs / h_secs)` sub-steps of `dt_secs / n`, so the
    /// control period is exact (the default divides it: 2000 sub-steps).
    pub h_secs: f64,
    /// Episode length in control steps. Default 15 (3 s).
    pub horizon_steps: usize,
    /// Lower mechanical stop in degrees (inelastic). Default 0.
    pub alpha_min_deg: f64,
    /// Upper mechanical stop in degrees (inelastic). Default 100.
    pub alpha_max_deg: f64,
    /// Lower action bound in volts. Default −20.
    pub u_min_volts: f64,
    /// Upper action bound in volts. Default 20.
    pub u_max_volts: f64,
    /// Start angle α₀ in degrees. Default 10 (inside the limp-home band, so
    /// a rest state).
    pub alpha0_deg: f64,
    /// Start angular velocity ω₀ in deg/s. Default 0.
    pub omega0_deg_per_s: f64,
    /// Observation noise standard deviation on α, degrees. Default 0.2.
    pub obs_noise_alpha_deg: f64,
    /// Observation noise standard deviation on ω, deg/s. Default 1.
    pub obs_noise_omega_deg_per_s: f64,
    /// Whether process (torque) noise is on. Default false.
    pub torque_noise_enabled: bool,
    /// Standard deviation of the torque noise in deg/s², used only when
    /// `torque_noise_enabled`. Default 1. One draw per control step, added to
    /// the external torque and held over the step like the action (our
    /// choice; the specification does not say).
    pub torque_noise_std_deg_per_s2: f64,
    /// Saturating cost.
    pub cost: CostConfig,
    /// Success criterion.
    pub success: SuccessConfig,
}

impl Default for ValveConfig {
    fn default() -> Self {
        Self {
            ks: 1.5,
            kd: 3.0,
            kf: 6.0,
            cs: 20.0,
            kj: 50.0,
            r_ohm: 4.0,
            dt_secs: 0.2,
            h_secs: 1e-4,
            horizon_steps: 15,
            alpha_min_deg: 0.0,
            alpha_max_deg: 100.0,
            u_min_volts: -20.0,
            u_max_volts: 20.0,
            alpha0_deg: 10.0,
            omega0_deg_per_s: 0.0,
            obs_noise_alpha_deg: 0.2,
            obs_noise_omega_deg_per_s: 1.0,
            torque_noise_enabled: false,
            torque_noise_std_deg_per_s2: 1.0,
            cost: CostConfig::default(),
            success: SuccessConfig::default(),
        }
    }
}

/// Saturating cost `c(s) = 1 − exp(−½ (s−g)ᵀ W (s−g))` with
/// `W = diag(w_alpha_per_deg2, w_omega_secs2_per_deg2)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostConfig {
    /// Goal angle in degrees. Default 90.
    pub goal_alpha_deg: f64,
    /// Goal angular velocity in deg/s. Default 0.
    pub goal_omega_deg_per_s: f64,
    /// `W[0][0]` in 1/deg²: `1/σ_c²` with σ_c = 10°, so default 0.01.
    pub w_alpha_per_deg2: f64,
    /// `W[1][1]` in s²/deg². Default 0 (velocity not penalised).
    pub w_omega_secs2_per_deg2: f64,
}

impl Default for CostConfig {
    fn default() -> Self {
        Self {
            goal_alpha_deg: 90.0,
            goal_omega_deg_per_s: 0.0,
            w_alpha_per_deg2: 1.0 / (10.0 * 10.0),
            w_omega_secs2_per_deg2: 0.0,
        }
    }
}

impl CostConfig {
    /// Goal state `g = (α, ω)`, for building the learner's cost.
    pub fn goal(&self) -> [f64; 2] {
        [self.goal_alpha_deg, self.goal_omega_deg_per_s]
    }

    /// Weight matrix `W` (diagonal), for building the learner's cost.
    pub fn weight_matrix(&self) -> [[f64; 2]; 2] {
        [
            [self.w_alpha_per_deg2, 0.0],
            [0.0, self.w_omega_secs2_per_deg2],
        ]
    }

    fn validate(&self) -> Result<(), ConfigError> {
        finite("cost.goal_alpha_deg", self.goal_alpha_deg)?;
        finite("cost.goal_omega_deg_per_s", self.goal_omega_deg_per_s)?;
        non_negative("cost.w_alpha_per_deg2", self.w_alpha_per_deg2)?;
        non_negative("cost.w_omega_secs2_per_deg2", self.w_omega_secs2_per_deg2)?;
        Ok(())
    }
}

/// Success: mean |α − target| over the last `window_steps` states below
/// `tolerance_deg`. Scored separately from the cost, which saturates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SuccessConfig {
    /// Target angle in degrees. Default 90.
    pub target_alpha_deg: f64,
    /// Number of final states averaged. Default 5.
    pub window_steps: usize,
    /// Threshold on the mean absolute error, degrees (strict). Default 3.
    pub tolerance_deg: f64,
}

impl Default for SuccessConfig {
    fn default() -> Self {
        Self {
            target_alpha_deg: 90.0,
            window_steps: 5,
            tolerance_deg: 3.0,
        }
    }
}

impl SuccessConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        finite("success.target_alpha_deg", self.target_alpha_deg)?;
        if self.window_steps == 0 {
            return Err(ConfigError::OutOfRange {
                field: "success.window_steps",
                value: 0.0,
                requirement: "must be at least 1",
            });
        }
        positive("success.tolerance_deg", self.tolerance_deg)?;
        Ok(())
    }
}

impl ValveConfig {
    /// Checks every field once; [`crate::Valve::new`] calls it. Returns the
    /// first bad field found.
    ///
    /// Requirements: all reals finite; `ks`, `kd`, `kf` ≥ 0; `kj`, `r_ohm`,
    /// `dt_secs`, `h_secs` > 0 with `h_secs ≤ dt_secs` and at most
    /// [`MAX_SUBSTEPS_PER_STEP`] sub-steps; `alpha_min_deg < alpha_max_deg`
    /// with the start angle between them; `u_min_volts < u_max_volts`; noise
    /// deviations ≥ 0; `horizon_steps` ≥ 1; the cost weights ≥ 0; the success
    /// window between 1 and `horizon_steps`, its tolerance > 0.
    pub fn validate(&self) -> Result<(), ConfigError> {
        non_negative("ks", self.ks)?;
        non_negative("kd", self.kd)?;
        non_negative("kf", self.kf)?;
        finite("cs", self.cs)?;
        positive("kj", self.kj)?;
        positive("r_ohm", self.r_ohm)?;

        positive("dt_secs", self.dt_secs)?;
        positive("h_secs", self.h_secs)?;
        if self.h_secs > self.dt_secs {
            return Err(ConfigError::OutOfRange {
                field: "h_secs",
                value: self.h_secs,
                requirement: "must not exceed dt_secs",
            });
        }
        if self.dt_secs / self.h_secs > MAX_SUBSTEPS_PER_STEP as f64 {
            return Err(ConfigError::OutOfRange {
                field: "h_secs",
                value: self.h_secs,
                requirement: "dt_secs / h_secs must be at most 1e7 sub-steps",
            });
        }
        if self.horizon_steps == 0 {
            return Err(ConfigError::OutOfRange {
                field: "horizon_steps",
                value: 0.0,
                requirement: "must be at least 1",
            });
        }

        finite("alpha_min_deg", self.alpha_min_deg)?;
        finite("alpha_max_deg", self.alpha_max_deg)?;
        if self.alpha_max_deg <= self.alpha_min_deg {
            return Err(ConfigError::OutOfRange {
                field: "alpha_max_deg",
                value: self.alpha_max_deg,
                requirement: "must be greater than alpha_min_deg",
            });
        }
        finite("u_min_volts", self.u_min_volts)?;
        finite("u_max_volts", self.u_max_volts)?;
        if self.u_max_volts <= self.u_min_volts {
            return Err(ConfigError::OutOfRange {
                field: "u_max_volts",
                value: self.u_max_volts,
                requirement: "must be greater than u_min_volts",
            });
        }

        finite("alpha0_deg", self.alpha0_deg)?;
        if !(self.alpha_min_deg..=self.alpha_max_deg).contains(&self.alpha0_deg) {
            return Err(ConfigError::OutOfRange {
                field: "alpha0_deg",
                value: self.alpha0_deg,
                requirement: "must lie between alpha_min_deg and alpha_max_deg",
            });
        }
        finite("omega0_deg_per_s", self.omega0_deg_per_s)?;

        non_negative("obs_noise_alpha_deg", self.obs_noise_alpha_deg)?;
        non_negative("obs_noise_omega_deg_per_s", self.obs_noise_omega_deg_per_s)?;
        non_negative(
            "torque_noise_std_deg_per_s2",
            self.torque_noise_std_deg_per_s2,
        )?;

        self.cost.validate()?;
        self.success.validate()?;
        if self.success.window_steps > self.horizon_steps {
            return Err(ConfigError::OutOfRange {
                field: "success.window_steps",
                value: self.success.window_steps as f64,
                requirement: "must not exceed horizon_steps",
            });
        }
        Ok(())
    }

    /// Number of internal sub-steps per control period:
    /// `ceil(dt_secs / h_secs)`, ignoring a relative excess of 1e-9 so that
    /// 0.2 / 1e-4 is 2000, not 2001. Meaningful for a validated config; for
    /// any other it is still bounded to `1..=MAX_SUBSTEPS_PER_STEP`, so the
    /// integrator always terminates.
    pub fn substeps_per_step(&self) -> usize {
        let ratio = self.dt_secs / self.h_secs;
        // `max` and `min` also map NaN to a bound; the cast is then exact.
        (ratio * (1.0 - 1e-9))
            .ceil()
            .max(1.0)
            .min(MAX_SUBSTEPS_PER_STEP as f64) as usize
    }

    /// Drive gain `Kj / R` in (deg/s²)/V.
    pub fn drive_gain(&self) -> f64 {
        self.kj / self.r_ohm
    }

    /// Voltage that makes the external torque vanish at `alpha_deg`:
    /// `u* = (Ks·α − Cs)·R/Kj`; 9.20 V at 90° by default.
    pub fn hold_voltage(&self, alpha_deg: f64) -> f64 {
        (self.ks * alpha_deg - self.cs) / self.drive_gain()
    }

    /// Voltages `(low, high)` for which a valve at rest at `alpha_deg` stays
    /// at rest (|τ_ext| ≤ Kf): 8.72–9.68 V at 90° by default.
    pub fn stiction_band_volts(&self, alpha_deg: f64) -> (f64, f64) {
        let u_star = self.hold_voltage(alpha_deg);
        let half = self.kf / self.drive_gain();
        (u_star - half, u_star + half)
    }

    /// Angles `(low, high)` in degrees where a valve at rest under a constant
    /// `u_volts` stays at rest: `[(Cs + Kj/R·u − Kf)/Ks, (Cs + Kj/R·u + Kf)/Ks]`.
    /// With u = 0 this is the limp-home band 9.33°–17.33°. Requires `ks > 0`
    /// (with `ks = 0` the band is empty or unbounded; the result is then
    /// infinite or NaN).
    pub fn rest_band_deg(&self, u_volts: f64) -> (f64, f64) {
        let drive = self.cs + self.drive_gain() * u_volts;
        ((drive - self.kf) / self.ks, (drive + self.kf) / self.ks)
    }
}

fn finite(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::NonFinite { field, value })
    }
}

fn non_negative(field: &'static str, value: f64) -> Result<(), ConfigError> {
    finite(field, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            requirement: "must be non-negative",
        })
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    finite(field, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            requirement: "must be positive",
        })
    }
}
