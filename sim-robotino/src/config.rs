//! Every constant of the Robotino model, as configuration.
//!
//! [`RobotinoConfig::default`] is the specification (`specs/simulators.md`
//! section 2). Missing fields in a serialised config take their defaults and
//! unknown fields are rejected, so a typo in an experiment file is an error,
//! not a silently ignored line. [`RobotinoConfig::validate`] checks every
//! field once and names the first bad one.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Upper limit on internal sub-steps per control period, so a mistyped
/// `h_secs` cannot turn one step into hours of work.
pub const MAX_SUBSTEPS_PER_STEP: usize = 1_000_000;

/// Parameters of the simulator: timing, base, pneumatics, arm geometry,
/// tracking noise, initial state, targets and cost. SI units (metres,
/// seconds, radians) except pressures in bar and fixed angles of the
/// geometry in degrees (named `_deg`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotinoConfig {
    /// Control period Δt in seconds (tracking at 2 Hz). Default 0.5.
    pub dt_secs: f64,
    /// Internal integration step `h` in seconds. Default 0.005. The
    /// simulator uses `n = ceil(dt_secs / h_secs)` sub-steps of `dt_secs / n`
    /// so the control period is exact (100 sub-steps by default).
    pub h_secs: f64,
    /// Omni-directional base.
    pub base: BaseConfig,
    /// Pressure and bellow-length dynamics.
    pub pneumatics: PneumaticsConfig,
    /// Arm geometry: segments, mount, tool.
    pub arm: ArmConfig,
    /// Noise of the optical tracking that produces the observation.
    pub tracking: TrackingNoiseConfig,
    /// State at reset.
    pub initial: InitialConfig,
    /// The grasp targets of the experiments.
    pub targets: TargetsConfig,
    /// The task's saturating cost.
    pub cost: CostConfig,
}

impl Default for RobotinoConfig {
    fn default() -> Self {
        Self {
            dt_secs: 0.5,
            h_secs: 0.005,
            base: BaseConfig::default(),
            pneumatics: PneumaticsConfig::default(),
            arm: ArmConfig::default(),
            tracking: TrackingNoiseConfig::default(),
            initial: InitialConfig::default(),
            targets: TargetsConfig::default(),
            cost: CostConfig::default(),
        }
    }
}

/// The omni-directional base (planar SE(2)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaseConfig {
    /// Bound of |v_x| (robot frame, forward), m/s; the command is clipped to
    /// it. Default 0.10.
    pub max_vx_mps: f64,
    /// Bound of |v_y| (robot frame, left), m/s. Default 0.10.
    pub max_vy_mps: f64,
    /// Bound of |ω_z|, rad/s. Default 0.30.
    pub max_omega_rad_per_s: f64,
    /// Time constant τ_b of the first-order velocity response, seconds.
    /// Default 0.1; 0 makes the response instantaneous.
    pub tau_secs: f64,
    /// Standard deviation of the relative wheel slip ε: each control step
    /// every command axis is multiplied by `1 + ε`, ε ~ N(0, slip_std²).
    /// Dimensionless. Default 0.03.
    pub slip_std: f64,
    /// Mounting angles of the three omni wheels around the centre, degrees.
    /// Default (0, 120, 240). Used only by
    /// [`BaseConfig::wheel_speeds_rad_per_s`], for a wheel-level model.
    pub wheel_angles_deg: [f64; 3],
    /// Distance of the wheels from the centre, metres. Default 0.132.
    pub wheel_distance_m: f64,
    /// Wheel radius, metres. Default 0.04.
    pub wheel_radius_m: f64,
}

impl Default for BaseConfig {
    fn default() -> Self {
        Self {
            max_vx_mps: 0.10,
            max_vy_mps: 0.10,
            max_omega_rad_per_s: 0.30,
            tau_secs: 0.1,
            slip_std: 0.03,
            wheel_angles_deg: [0.0, 120.0, 240.0],
            wheel_distance_m: 0.132,
            wheel_radius_m: 0.04,
        }
    }
}

impl BaseConfig {
    /// Angular speeds of the three wheels, rad/s, for a body velocity
    /// `(v_x, v_y, ω_z)` (m/s, m/s, rad/s): wheel `i` at angle `α_i` rolls
    /// tangentially, `(−sin α_i · v_x + cos α_i · v_y + R · ω_z) / r`.
    /// The simulator moves the base at body level; this is the map a
    /// wheel-level model or a real-robot bridge needs.
    pub fn wheel_speeds_rad_per_s(&self, body_velocity: [f64; 3]) -> [f64; 3] {
        let [vx, vy, omega] = body_velocity;
        self.wheel_angles_deg.map(|deg| {
            let (s, c) = deg.to_radians().sin_cos();
            (-s * vx + c * vy + self.wheel_distance_m * omega) / self.wheel_radius_m
        })
    }

    fn validate(&self) -> Result<(), ConfigError> {
        positive("base.max_vx_mps", self.max_vx_mps)?;
        positive("base.max_vy_mps", self.max_vy_mps)?;
        positive("base.max_omega_rad_per_s", self.max_omega_rad_per_s)?;
        non_negative("base.tau_secs", self.tau_secs)?;
        non_negative("base.slip_std", self.slip_std)?;
        for (i, &a) in self.wheel_angles_deg.iter().enumerate() {
            finite(&format!("base.wheel_angles_deg[{i}]"), a)?;
        }
        positive("base.wheel_distance_m", self.wheel_distance_m)?;
        positive("base.wheel_radius_m", self.wheel_radius_m)?;
        Ok(())
    }
}

/// Pressure set-points, pressure lag and bellow lengths.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PneumaticsConfig {
    /// Lowest pressure (set-point and actual), bar. Default 0.
    pub min_pressure_bar: f64,
    /// Highest pressure (set-point and actual), bar. Default 1.5. Also the
    /// normalisation of the length curve, `f(p / max_pressure_bar)`.
    pub max_pressure_bar: f64,
    /// Bound of |Δp| per control step and bellow, bar. Default 0.3.
    pub max_delta_bar: f64,
    /// Time constant τ_p of the pressure lag, seconds. Default 0.1.
    pub tau_pressure_secs: f64,
    /// Standard deviation of the pressure noise added every sub-step, bar.
    /// Default 0.002.
    pub pressure_noise_std_bar: f64,
    /// Time constant τ_l of the length lag, seconds. Default 0.1.
    pub tau_length_secs: f64,
    /// Relative elongation ε at full pressure: `l_eq(p_max) = L0 (1 + ε)`.
    /// Default 0.30.
    pub elongation: f64,
    /// Rate `k` of the saturating curve `f(x) = (1 − e^{−k x}) / (1 − e^{−k})`.
    /// Default 1.2.
    pub saturation_rate: f64,
    /// Optional play-operator hysteresis on the bellow lengths.
    pub hysteresis: HysteresisConfig,
}

impl Default for PneumaticsConfig {
    fn default() -> Self {
        Self {
            min_pressure_bar: 0.0,
            max_pressure_bar: 1.5,
            max_delta_bar: 0.3,
            tau_pressure_secs: 0.1,
            pressure_noise_std_bar: 0.002,
            tau_length_secs: 0.1,
            elongation: 0.30,
            saturation_rate: 1.2,
            hysteresis: HysteresisConfig::default(),
        }
    }
}

impl PneumaticsConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        non_negative("pneumatics.min_pressure_bar", self.min_pressure_bar)?;
        finite("pneumatics.max_pressure_bar", self.max_pressure_bar)?;
        if self.max_pressure_bar <= self.min_pressure_bar {
            return Err(out_of_range(
                "pneumatics.max_pressure_bar",
                self.max_pressure_bar,
                "must be greater than min_pressure_bar",
            ));
        }
        positive("pneumatics.max_delta_bar", self.max_delta_bar)?;
        non_negative("pneumatics.tau_pressure_secs", self.tau_pressure_secs)?;
        non_negative(
            "pneumatics.pressure_noise_std_bar",
            self.pressure_noise_std_bar,
        )?;
        non_negative("pneumatics.tau_length_secs", self.tau_length_secs)?;
        finite("pneumatics.elongation", self.elongation)?;
        if self.elongation <= -1.0 {
            return Err(out_of_range(
                "pneumatics.elongation",
                self.elongation,
                "must be greater than -1 so bellow lengths stay positive",
            ));
        }
        positive("pneumatics.saturation_rate", self.saturation_rate)?;
        self.hysteresis.validate()
    }
}

/// Play operator on each bellow length: the effective length follows the
/// lagged length only once it has moved more than `half_width_m` away.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HysteresisConfig {
    /// Whether the play operator is on. Default false.
    pub enabled: bool,
    /// Half-width of the play, metres. Default 0.0015 (±1.5 mm).
    pub half_width_m: f64,
}

impl Default for HysteresisConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            half_width_m: 0.0015,
        }
    }
}

impl HysteresisConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        non_negative("pneumatics.hysteresis.half_width_m", self.half_width_m)
    }
}

/// Geometry of the arm: two segments, the mount on the base, the tool.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArmConfig {
    /// Segment 1 (at the mount), then segment 2.
    pub segments: [SegmentConfig; 2],
    /// Position of the arm's mount in the base frame, metres. Default
    /// (0.15, 0, 0.42) (our assumption: no published dimensions).
    pub mount_translation_m: [f64; 3],
    /// Mount orientation `R = R_y(mount_pitch_deg) · R_z(mount_yaw_deg)`:
    /// pitch part, degrees. Default 135 (a straight arm points forward and
    /// 45° down).
    pub mount_pitch_deg: f64,
    /// Mount orientation, yaw part, degrees. Default 180.
    pub mount_yaw_deg: f64,
    /// Wrist and Fin-Ray gripper: the TCP sits this far along the tip's z
    /// axis beyond segment 2, metres. Default 0.10.
    pub tool_length_m: f64,
}

impl Default for ArmConfig {
    fn default() -> Self {
        Self {
            segments: [
                SegmentConfig {
                    rest_length_m: 0.14,
                    bellow_distance_m: 0.040,
                    first_bellow_angle_deg: 0.0,
                },
                SegmentConfig {
                    rest_length_m: 0.12,
                    bellow_distance_m: 0.034,
                    first_bellow_angle_deg: 0.0,
                },
            ],
            mount_translation_m: [0.15, 0.0, 0.42],
            mount_pitch_deg: 135.0,
            mount_yaw_deg: 180.0,
            tool_length_m: 0.10,
        }
    }
}

impl ArmConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        for (i, s) in self.segments.iter().enumerate() {
            s.validate(i)?;
        }
        for (i, &t) in self.mount_translation_m.iter().enumerate() {
            finite(&format!("arm.mount_translation_m[{i}]"), t)?;
        }
        finite("arm.mount_pitch_deg", self.mount_pitch_deg)?;
        finite("arm.mount_yaw_deg", self.mount_yaw_deg)?;
        non_negative("arm.tool_length_m", self.tool_length_m)
    }
}

/// One continuum segment: three bellows at 120° spacing around the
/// backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentConfig {
    /// Bellow length at zero pressure L0, metres. Defaults 0.14 (segment 1)
    /// and 0.12 (segment 2).
    pub rest_length_m: f64,
    /// Distance d of the bellows from the backbone, metres. Defaults 0.040
    /// and 0.034.
    pub bellow_distance_m: f64,
    /// Angle β₁ of the first bellow around the segment's z axis, degrees;
    /// the others sit at β₁ + 120° and β₁ + 240° (the curvature formula
    /// assumes equal spacing). Default 0.
    pub first_bellow_angle_deg: f64,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        ArmConfig::default().segments[0].clone()
    }
}

impl SegmentConfig {
    fn validate(&self, index: usize) -> Result<(), ConfigError> {
        positive(
            &format!("arm.segments[{index}].rest_length_m"),
            self.rest_length_m,
        )?;
        positive(
            &format!("arm.segments[{index}].bellow_distance_m"),
            self.bellow_distance_m,
        )?;
        finite(
            &format!("arm.segments[{index}].first_bellow_angle_deg"),
            self.first_bellow_angle_deg,
        )
    }
}

/// Standard deviations of the tracking noise added to every observation
/// (at 2 Hz). Zero turns a component off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingNoiseConfig {
    /// On x_b and y_b, metres. Default 0.003.
    pub base_position_std_m: f64,
    /// On θ_b, radians. Default 0.005.
    pub base_heading_std_rad: f64,
    /// On the TCP x, y, z, metres. Default 0.005.
    pub tcp_position_std_m: f64,
    /// On the TCP roll, pitch, yaw, radians. Default 0.0175 (1°).
    pub tcp_angle_std_rad: f64,
}

impl Default for TrackingNoiseConfig {
    fn default() -> Self {
        Self {
            base_position_std_m: 0.003,
            base_heading_std_rad: 0.005,
            tcp_position_std_m: 0.005,
            tcp_angle_std_rad: 0.0175,
        }
    }
}

impl TrackingNoiseConfig {
    /// The nine standard deviations in state order.
    pub fn std_devs(&self) -> [f64; 9] {
        let (bp, bh) = (self.base_position_std_m, self.base_heading_std_rad);
        let (tp, ta) = (self.tcp_position_std_m, self.tcp_angle_std_rad);
        [bp, bp, bh, tp, tp, tp, ta, ta, ta]
    }

    fn validate(&self) -> Result<(), ConfigError> {
        non_negative("tracking.base_position_std_m", self.base_position_std_m)?;
        non_negative("tracking.base_heading_std_rad", self.base_heading_std_rad)?;
        non_negative("tracking.tcp_position_std_m", self.tcp_position_std_m)?;
        non_negative("tracking.tcp_angle_std_rad", self.tcp_angle_std_rad)
    }
}

/// State at reset: the base at rest at `base_pose`, every bellow at rest
/// (set-point = pressure, length = `l_eq(pressure)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitialConfig {
    /// (x_b m, y_b m, θ_b rad) in the world. Default (0, 0, 0).
    pub base_pose: [f64; 3],
    /// Pressures of the six bellows (segment 1 first), bar. Default 0.3
    /// each (arm straight).
    pub pressures_bar: [f64; 6],
}

impl Default for InitialConfig {
    fn default() -> Self {
        Self {
            base_pose: [0.0; 3],
            pressures_bar: [0.3; 6],
        }
    }
}

/// A grasp target: the TCP goal pose and a configuration that reaches it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Target {
    /// Goal g = (x, y, z, roll, pitch, yaw) of the TCP in the world, metres
    /// and radians.
    pub tcp_pose: [f64; 6],
    /// A base pose (x_b, y_b, θ_b) from which the target is reachable.
    pub witness_base_pose: [f64; 3],
    /// Pressures (bar, segment 1 first) that, at rest and at the witness
    /// base pose, put the TCP at the goal.
    pub witness_pressures_bar: [f64; 6],
}

impl Target {
    /// The mug on the floor of the spec.
    pub fn mug() -> Self {
        Self {
            tcp_pose: [0.640, 0.408, 0.071, 0.0, 0.511, 0.500],
            witness_base_pose: [0.35, 0.25, 0.50],
            witness_pressures_bar: [1.0, 0.45, 0.45, 0.8, 0.3, 0.3],
        }
    }

    /// The watering-can handle of the spec.
    pub fn watering_can() -> Self {
        Self {
            tcp_pose: [0.830, 0.298, 0.233, 0.0, -0.319, 0.300],
            witness_base_pose: [0.35, 0.15, 0.30],
            witness_pressures_bar: [0.25, 1.2, 1.2, 0.5, 0.3, 0.3],
        }
    }

    fn validate(&self, name: &str) -> Result<(), ConfigError> {
        for (i, &v) in self.tcp_pose.iter().enumerate() {
            finite(&format!("targets.{name}.tcp_pose[{i}]"), v)?;
        }
        for (i, &v) in self.witness_base_pose.iter().enumerate() {
            finite(&format!("targets.{name}.witness_base_pose[{i}]"), v)?;
        }
        for (i, &v) in self.witness_pressures_bar.iter().enumerate() {
            finite(&format!("targets.{name}.witness_pressures_bar[{i}]"), v)?;
        }
        Ok(())
    }
}

/// The two targets of the experiments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TargetsConfig {
    /// Mug on the floor (learning task).
    pub mug: Target,
    /// Watering-can handle (generalisation task).
    pub watering_can: Target,
}

impl Default for TargetsConfig {
    fn default() -> Self {
        Self {
            mug: Target::mug(),
            watering_can: Target::watering_can(),
        }
    }
}

impl TargetsConfig {
    /// The target named `id`.
    pub fn get(&self, id: TargetId) -> &Target {
        match id {
            TargetId::Mug => &self.mug,
            TargetId::WateringCan => &self.watering_can,
        }
    }
}

/// Which target the cost aims at; `"mug"` or `"watering-can"` in files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetId {
    /// [`TargetsConfig::mug`].
    #[default]
    Mug,
    /// [`TargetsConfig::watering_can`].
    WateringCan,
}

/// `c = c_wide + c_peak`, each `1 − exp(−½ eᵀ W e)` on the TCP pose error
/// `e` with `W = diag(1 / width²)`; base dimensions have weight 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostConfig {
    /// The goal. Default the mug.
    pub target: TargetId,
    /// Widths of the wide cost on (x, y, z, roll, pitch, yaw), metres and
    /// radians. Default (0.25 ×3, 0.8 ×3).
    pub wide_widths: [f64; 6],
    /// Widths of the peaked cost. Default (0.05 ×3, 0.2 ×3).
    pub peak_widths: [f64; 6],
}

impl Default for CostConfig {
    fn default() -> Self {
        Self {
            target: TargetId::Mug,
            wide_widths: [0.25, 0.25, 0.25, 0.8, 0.8, 0.8],
            peak_widths: [0.05, 0.05, 0.05, 0.2, 0.2, 0.2],
        }
    }
}

impl CostConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        for (i, &w) in self.wide_widths.iter().enumerate() {
            positive(&format!("cost.wide_widths[{i}]"), w)?;
        }
        for (i, &w) in self.peak_widths.iter().enumerate() {
            positive(&format!("cost.peak_widths[{i}]"), w)?;
        }
        Ok(())
    }
}

impl RobotinoConfig {
    /// Checks every field once; [`crate::Robotino::new`] calls it. Returns
    /// the first bad field found.
    ///
    /// Requirements: all reals finite; `dt_secs`, `h_secs` > 0 with
    /// `h_secs ≤ dt_secs` and at most [`MAX_SUBSTEPS_PER_STEP`] sub-steps;
    /// speed bounds, lengths, distances, the pressure span, `max_delta_bar`,
    /// `saturation_rate` and cost widths > 0; time constants, noise levels,
    /// the hysteresis width and the tool length ≥ 0; `elongation` > −1;
    /// `0 ≤ min_pressure_bar < max_pressure_bar`; the initial and witness
    /// pressures within that range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("dt_secs", self.dt_secs)?;
        positive("h_secs", self.h_secs)?;
        if self.h_secs > self.dt_secs {
            return Err(out_of_range(
                "h_secs",
                self.h_secs,
                "must not exceed dt_secs",
            ));
        }
        if self.dt_secs / self.h_secs > MAX_SUBSTEPS_PER_STEP as f64 {
            return Err(out_of_range(
                "h_secs",
                self.h_secs,
                "dt_secs / h_secs must be at most 1e6 sub-steps",
            ));
        }
        self.base.validate()?;
        self.pneumatics.validate()?;
        self.arm.validate()?;
        self.tracking.validate()?;

        for (i, &v) in self.initial.base_pose.iter().enumerate() {
            finite(&format!("initial.base_pose[{i}]"), v)?;
        }
        self.check_pressures("initial.pressures_bar", &self.initial.pressures_bar)?;

        self.targets.mug.validate("mug")?;
        self.targets.watering_can.validate("watering_can")?;
        self.check_pressures(
            "targets.mug.witness_pressures_bar",
            &self.targets.mug.witness_pressures_bar,
        )?;
        self.check_pressures(
            "targets.watering_can.witness_pressures_bar",
            &self.targets.watering_can.witness_pressures_bar,
        )?;
        self.cost.validate()
    }

    /// Number of internal sub-steps per control period:
    /// `ceil(dt_secs / h_secs)`, ignoring a relative excess of 1e-9 so that
    /// 0.5 / 0.005 is 100, not 101. Bounded to `1..=MAX_SUBSTEPS_PER_STEP`
    /// for any config, so the integrator always terminates.
    pub fn substeps_per_step(&self) -> usize {
        let ratio = self.dt_secs / self.h_secs;
        // `max` and `min` also map NaN to a bound; the cast is then exact.
        (ratio * (1.0 - 1e-9))
            .ceil()
            .max(1.0)
            .min(MAX_SUBSTEPS_PER_STEP as f64) as usize
    }

    /// The target the cost aims at.
    pub fn goal(&self) -> &Target {
        self.targets.get(self.cost.target)
    }

    fn check_pressures(&self, field: &str, pressures: &[f64; 6]) -> Result<(), ConfigError> {
        let (lo, hi) = (
            self.pneumatics.min_pressure_bar,
            self.pneumatics.max_pressure_bar,
        );
        for (i, &p) in pressures.iter().enumerate() {
            let name = format!("{field}[{i}]");
            finite(&name, p)?;
            if !(lo..=hi).contains(&p) {
                return Err(out_of_range(
                    &name,
                    p,
                    "must lie between min_pressure_bar and max_pressure_bar",
                ));
            }
        }
        Ok(())
    }
}

fn out_of_range(field: &str, value: f64, requirement: &'static str) -> ConfigError {
    ConfigError::OutOfRange {
        field: field.to_owned(),
        value,
        requirement,
    }
}

fn finite(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::NonFinite {
            field: field.to_owned(),
            value,
        })
    }
}

fn positive(field: &str, value: f64) -> Result<(), ConfigError> {
    finite(field, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(out_of_range(field, value, "must be positive"))
    }
}

fn non_negative(field: &str, value: f64) -> Result<(), ConfigError> {
    finite(field, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(out_of_range(field, value, "must not be negative"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_has_100_substeps() {
        let c = RobotinoConfig::default();
        assert_eq!(c.validate(), Ok(()));
        assert_eq!(c.substeps_per_step(), 100);
        assert_eq!(c.goal(), &Target::mug());
    }

    #[test]
    fn validate_names_the_bad_field() {
        type Spoil = fn(&mut RobotinoConfig);
        let cases: [(Spoil, &str); 11] = [
            (|c| c.h_secs = 1.0, "h_secs"),
            (|c| c.dt_secs = f64::NAN, "dt_secs"),
            (|c| c.base.tau_secs = -0.1, "base.tau_secs"),
            (
                |c| c.arm.segments[1].bellow_distance_m = 0.0,
                "arm.segments[1].bellow_distance_m",
            ),
            (
                |c| c.initial.pressures_bar[4] = 1.6,
                "initial.pressures_bar[4]",
            ),
            (
                |c| c.pneumatics.max_pressure_bar = 0.0,
                "pneumatics.max_pressure_bar",
            ),
            (|c| c.pneumatics.elongation = -1.0, "pneumatics.elongation"),
            (
                |c| c.pneumatics.hysteresis.half_width_m = -1e-3,
                "pneumatics.hysteresis.half_width_m",
            ),
            (|c| c.cost.peak_widths[5] = 0.0, "cost.peak_widths[5]"),
            (
                |c| c.targets.watering_can.witness_pressures_bar[0] = -0.1,
                "targets.watering_can.witness_pressures_bar[0]",
            ),
            (
                |c| c.tracking.tcp_angle_std_rad = f64::INFINITY,
                "tracking.tcp_angle_std_rad",
            ),
        ];
        for (spoil, field) in cases {
            let mut c = RobotinoConfig::default();
            spoil(&mut c);
            let err = c.validate().unwrap_err();
            assert_eq!(err.field(), field, "{err}");
            assert!(err.to_string().contains(field));
        }
    }

    #[test]
    fn serde_round_trip_defaults_and_unknown_fields() {
        let c = RobotinoConfig::default();
        let json = serde_json::to_string(&c).unwrap();
        let back: RobotinoConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c);

        let partial: RobotinoConfig =
            serde_json::from_str(r#"{"cost": {"target": "watering-can"}, "dt_secs": 0.25}"#)
                .unwrap();
        assert_eq!(partial.dt_secs, 0.25);
        assert_eq!(partial.cost.target, TargetId::WateringCan);
        assert_eq!(partial.goal(), &Target::watering_can());
        assert_eq!(partial.base, BaseConfig::default());

        assert!(serde_json::from_str::<RobotinoConfig>(r#"{"dt_sec": 0.5}"#).is_err());
        assert!(serde_json::from_str::<RobotinoConfig>(r#"{"base": {"tau": 0.5}}"#).is_err());
    }

    #[test]
    fn pure_rotation_turns_all_wheels_alike_and_translation_sums_to_zero() {
        let b = BaseConfig::default();
        let w = b.wheel_speeds_rad_per_s([0.0, 0.0, 0.3]);
        for wi in w {
            assert!((wi - 0.132 * 0.3 / 0.04).abs() < 1e-12);
        }
        // Wheels at 120° spacing: tangential directions sum to zero.
        let w = b.wheel_speeds_rad_per_s([0.07, -0.04, 0.0]);
        assert!(w.iter().sum::<f64>().abs() < 1e-12);
        assert!((w[0] - (-0.04 / 0.04)).abs() < 1e-12);
    }
}
