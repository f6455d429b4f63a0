//! Constant-curvature kinematics of one segment (Webster & Jones 2010) and
//! the chain from the world to the TCP.
//!
//! A segment's three bellows sit at angles `β_i = β₁ + (i − 1)·120°` and
//! distance `d` from the backbone. From the bellow lengths `l_i`:
//!
//! ```text
//! ℓ = (l₁ + l₂ + l₃) / 3                                   arc length
//! κ = 2·sqrt(l₁² + l₂² + l₃² − l₁l₂ − l₂l₃ − l₁l₃) / (d·(l₁ + l₂ + l₃))
//! φ = atan2(−Σ l_i sin β_i, −Σ l_i cos β_i)                 towards the shortest bellow
//! ```
//!
//! inverted by `l_i = ℓ (1 − κ d cos(β_i − φ))`. With `θ = κℓ` the segment
//! transform (tip in the segment's base frame) is
//! `R_z(φ) · [R_y(θ), ((1 − cos θ)/κ, 0, sin θ/κ)] · R_z(−φ)`, with the
//! series `ℓθ/2`, `ℓ(1 − θ²/6)` below `θ = `[`SMALL_BEND_RAD`].
//!
//! The chain is `world_from_tcp = world_from_base · base_from_mount ·
//! mount_from_tip1 · tip1_from_tip2 · tip2_from_tcp` with
//! `tip2_from_tcp = Trans_z(tool_length_m)`.

use nalgebra::{IsometryMatrix3, Rotation3, Translation3, Vector3};

use crate::config::{ArmConfig, PneumaticsConfig, RobotinoConfig, SegmentConfig};
use crate::error::KinematicsError;

/// Below this bend angle θ = κℓ the segment transform uses its series.
pub const SMALL_BEND_RAD: f64 = 1e-6;

/// Spacing of the bellows around a segment's backbone.
const BELLOW_SPACING_RAD: f64 = 2.0 * std::f64::consts::PI / 3.0;

/// Wraps an angle to (−π, π].
pub fn wrap_angle(angle_rad: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = angle_rad.rem_euclid(TAU);
    if r > PI {
        r - TAU
    } else {
        r
    }
}

/// Arc parameters of one constant-curvature segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArcParams {
    /// Backbone arc length ℓ, metres.
    pub arc_length_m: f64,
    /// Curvature κ ≥ 0, 1/m.
    pub curvature_per_m: f64,
    /// Angle φ of the bending plane about the segment's z axis, radians:
    /// the backbone bends towards direction `(cos φ, sin φ, 0)`.
    pub bending_plane_rad: f64,
}

impl ArcParams {
    /// Bend angle θ = κℓ, radians.
    pub fn bend_angle_rad(&self) -> f64 {
        self.curvature_per_m * self.arc_length_m
    }

    /// The tip frame in the segment's base frame:
    /// `R_z(φ) · [R_y(θ), ((1 − cos θ)/κ, 0, sin θ/κ)] · R_z(−φ)`.
    pub fn base_from_tip(&self) -> IsometryMatrix3<f64> {
        let ell = self.arc_length_m;
        let theta = self.bend_angle_rad();
        let (radial, axial) = if theta.abs() < SMALL_BEND_RAD {
            (ell * theta / 2.0, ell * (1.0 - theta * theta / 6.0))
        } else {
            let kappa = self.curvature_per_m;
            ((1.0 - theta.cos()) / kappa, theta.sin() / kappa)
        };
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), self.bending_plane_rad);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), theta);
        let rotation = rz * ry * rz.inverse();
        let translation = rz * Vector3::new(radial, 0.0, axial);
        IsometryMatrix3::from_parts(Translation3::from(translation), rotation)
    }

    /// The arc from the segment's base (tangent to +z) through a tip
    /// position `(x, y, z)` in the segment's base frame: `φ = atan2(y, x)`,
    /// `θ = 2·atan2(r, z)`, `κ = 2r / (r² + z²)`, `ℓ = θ/κ` with
    /// `r = hypot(x, y)`. The inverse of the translation of
    /// [`ArcParams::base_from_tip`]; a point on the +z axis gives the
    /// straight arc with φ = 0.
    pub fn from_tip_position(tip_m: [f64; 3]) -> Result<Self, KinematicsError> {
        let [x, y, z] = tip_m;
        let unreachable = |reason| KinematicsError::UnreachableTip {
            x_m: x,
            y_m: y,
            z_m: z,
            reason,
        };
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            return Err(unreachable("not finite"));
        }
        let r = x.hypot(y);
        if r == 0.0 {
            return if z > 0.0 {
                Ok(Self {
                    arc_length_m: z,
                    curvature_per_m: 0.0,
                    bending_plane_rad: 0.0,
                })
            } else {
                Err(unreachable("on the segment axis at or behind its base"))
            };
        }
        let theta = 2.0 * r.atan2(z);
        let r2 = r * r + z * z;
        Ok(Self {
            arc_length_m: theta * r2 / (2.0 * r),
            curvature_per_m: 2.0 * r / r2,
            bending_plane_rad: y.atan2(x),
        })
    }
}

impl SegmentConfig {
    /// Angles β_i of the three bellows, radians.
    pub fn bellow_angles_rad(&self) -> [f64; 3] {
        let b1 = self.first_bellow_angle_deg.to_radians();
        [b1, b1 + BELLOW_SPACING_RAD, b1 + 2.0 * BELLOW_SPACING_RAD]
    }

    /// Forward map: bellow lengths (metres, each finite and positive) to
    /// arc parameters. `φ` is in (−π, π]; for equal lengths κ = 0 and φ is
    /// meaningless (whatever `atan2` of the rounding gives).
    pub fn arc_from_lengths(&self, lengths_m: [f64; 3]) -> Result<ArcParams, KinematicsError> {
        for (index, &value) in lengths_m.iter().enumerate() {
            if !(value.is_finite() && value > 0.0) {
                return Err(KinematicsError::InvalidLength { index, value });
            }
        }
        let [l1, l2, l3] = lengths_m;
        let sum = l1 + l2 + l3;
        // l₁² + l₂² + l₃² − l₁l₂ − l₂l₃ − l₁l₃, written as half the sum of
        // squared differences: never negative, no cancellation.
        let spread = 0.5 * ((l1 - l2).powi(2) + (l2 - l3).powi(2) + (l3 - l1).powi(2));
        let curvature_per_m = 2.0 * spread.sqrt() / (self.bellow_distance_m * sum);
        let (mut s, mut c) = (0.0, 0.0);
        for (l, beta) in lengths_m.iter().zip(self.bellow_angles_rad()) {
            s += l * beta.sin();
            c += l * beta.cos();
        }
        Ok(ArcParams {
            arc_length_m: sum / 3.0,
            curvature_per_m,
            bending_plane_rad: wrap_angle((-s).atan2(-c)),
        })
    }

    /// Inverse map: `l_i = ℓ (1 − κ d cos(β_i − φ))`. Requires ℓ > 0,
    /// κ ≥ 0 and κ d < 1 (all lengths positive), all finite.
    pub fn lengths_from_arc(&self, arc: &ArcParams) -> Result<[f64; 3], KinematicsError> {
        let invalid = |reason| KinematicsError::InvalidArc {
            arc_length_m: arc.arc_length_m,
            curvature_per_m: arc.curvature_per_m,
            bending_plane_rad: arc.bending_plane_rad,
            reason,
        };
        if !(arc.arc_length_m.is_finite()
            && arc.curvature_per_m.is_finite()
            && arc.bending_plane_rad.is_finite())
        {
            return Err(invalid("not finite"));
        }
        if arc.arc_length_m <= 0.0 {
            return Err(invalid("arc length must be positive"));
        }
        if arc.curvature_per_m < 0.0 {
            return Err(invalid("curvature must not be negative"));
        }
        let kd = arc.curvature_per_m * self.bellow_distance_m;
        if kd >= 1.0 {
            return Err(invalid(
                "curvature times bellow distance must be below 1 (a bellow would have length <= 0)",
            ));
        }
        Ok(self
            .bellow_angles_rad()
            .map(|beta| arc.arc_length_m * (1.0 - kd * (beta - arc.bending_plane_rad).cos())))
    }
}

/// The base frame in the world: `Trans(x_b, y_b, 0) · R_z(θ_b)` for a base
/// pose `(x_b, y_b, θ_b)` (metres, radians).
pub fn world_from_base(base_pose: [f64; 3]) -> IsometryMatrix3<f64> {
    let [x, y, theta] = base_pose;
    IsometryMatrix3::from_parts(
        Translation3::new(x, y, 0.0),
        Rotation3::from_axis_angle(&Vector3::z_axis(), theta),
    )
}

/// ZYX Euler angles `(roll, pitch, yaw)` of `R = R_z(yaw) · R_y(pitch) ·
/// R_x(roll)`, each wrapped to (−π, π]; pitch in [−π/2, π/2].
pub fn zyx_euler_rad(rotation: &Rotation3<f64>) -> [f64; 3] {
    let m = rotation.matrix();
    let yaw = m[(1, 0)].atan2(m[(0, 0)]);
    let pitch = (-m[(2, 0)]).atan2(m[(0, 0)].hypot(m[(1, 0)]));
    let roll = m[(2, 1)].atan2(m[(2, 2)]);
    [wrap_angle(roll), wrap_angle(pitch), wrap_angle(yaw)]
}

impl ArmConfig {
    /// The mount frame in the base frame:
    /// `Trans(mount_translation_m) · R_y(mount_pitch_deg) · R_z(mount_yaw_deg)`.
    /// Its z axis is the direction of a straight arm.
    pub fn base_from_mount(&self) -> IsometryMatrix3<f64> {
        let [x, y, z] = self.mount_translation_m;
        let rotation =
            Rotation3::from_axis_angle(&Vector3::y_axis(), self.mount_pitch_deg.to_radians())
                * Rotation3::from_axis_angle(&Vector3::z_axis(), self.mount_yaw_deg.to_radians());
        IsometryMatrix3::from_parts(Translation3::new(x, y, z), rotation)
    }

    /// Arc parameters of both segments from the six bellow lengths
    /// (segment 1 first). An invalid length is reported by its index 0..6.
    pub fn arcs(&self, lengths_m: &[f64; 6]) -> Result<[ArcParams; 2], KinematicsError> {
        let segment = |k: usize| {
            let l = [lengths_m[3 * k], lengths_m[3 * k + 1], lengths_m[3 * k + 2]];
            self.segments[k]
                .arc_from_lengths(l)
                .map_err(|err| match err {
                    KinematicsError::InvalidLength { index, value } => {
                        KinematicsError::InvalidLength {
                            index: 3 * k + index,
                            value,
                        }
                    }
                    other => other,
                })
        };
        Ok([segment(0)?, segment(1)?])
    }

    /// The TCP frame in the mount frame:
    /// `mount_from_tip1 · tip1_from_tip2 · Trans_z(tool_length_m)`.
    pub fn mount_from_tcp(
        &self,
        lengths_m: &[f64; 6],
    ) -> Result<IsometryMatrix3<f64>, KinematicsError> {
        let [arc1, arc2] = self.arcs(lengths_m)?;
        let tip2_from_tcp = IsometryMatrix3::translation(0.0, 0.0, self.tool_length_m);
        Ok(arc1.base_from_tip() * arc2.base_from_tip() * tip2_from_tcp)
    }

    /// The TCP frame in the world for a base pose and six bellow lengths.
    pub fn world_from_tcp(
        &self,
        base_pose: [f64; 3],
        lengths_m: &[f64; 6],
    ) -> Result<IsometryMatrix3<f64>, KinematicsError> {
        Ok(world_from_base(base_pose) * self.base_from_mount() * self.mount_from_tcp(lengths_m)?)
    }

    /// The TCP pose as reported in the state: world position `(x, y, z)`
    /// and the ZYX Euler angles `(roll, pitch, yaw)` of
    /// `R_world_tcp · R_base_mountᵀ` (a straight arm reads `(0, 0, θ_b)`).
    pub fn tcp_pose(
        &self,
        base_pose: [f64; 3],
        lengths_m: &[f64; 6],
    ) -> Result<[f64; 6], KinematicsError> {
        let world_from_tcp = self.world_from_tcp(base_pose, lengths_m)?;
        let level = world_from_tcp.rotation * self.base_from_mount().rotation.inverse();
        let [roll, pitch, yaw] = zyx_euler_rad(&level);
        let p = world_from_tcp.translation.vector;
        Ok([p.x, p.y, p.z, roll, pitch, yaw])
    }
}

impl PneumaticsConfig {
    /// The saturating curve `f(x) = (1 − e^{−k x}) / (1 − e^{−k})` at
    /// `x = p / max_pressure_bar`: 0 at 0 bar, 1 at full pressure.
    pub fn length_curve(&self, pressure_bar: f64) -> f64 {
        let k = self.saturation_rate;
        let x = pressure_bar / self.max_pressure_bar;
        (-k * x).exp_m1() / (-k).exp_m1()
    }

    /// Static bellow length `l_eq(p) = L0 (1 + ε f(p / p_max))`, metres.
    pub fn rest_length_m(&self, segment: &SegmentConfig, pressure_bar: f64) -> f64 {
        segment.rest_length_m * (1.0 + self.elongation * self.length_curve(pressure_bar))
    }

    /// The inverse of [`PneumaticsConfig::rest_length_m`]: the pressure
    /// (bar) whose static length is `length_m`. Errors if no pressure in
    /// `[min_pressure_bar, max_pressure_bar]` gives it (or ε = 0).
    pub fn pressure_for_rest_length(
        &self,
        segment: &SegmentConfig,
        length_m: f64,
    ) -> Result<f64, KinematicsError> {
        let a = self.rest_length_m(segment, self.min_pressure_bar);
        let b = self.rest_length_m(segment, self.max_pressure_bar);
        let (lo, hi) = (a.min(b), a.max(b));
        if !(length_m.is_finite() && lo <= length_m && length_m <= hi) || lo == hi {
            return Err(KinematicsError::OutOfRange {
                what: "static bellow length, m",
                value: length_m,
                min: lo,
                max: hi,
            });
        }
        let k = self.saturation_rate;
        let f = (length_m / segment.rest_length_m - 1.0) / self.elongation;
        // e^{−k x} = 1 − f (1 − e^{−k})  ⇒  x = −ln(1 + f·expm1(−k)) / k.
        let x = -(f * (-k).exp_m1()).ln_1p() / k;
        Ok((x * self.max_pressure_bar).clamp(self.min_pressure_bar, self.max_pressure_bar))
    }

    /// Static lengths of the six bellows (segment 1 first) at `pressures_bar`.
    pub fn rest_lengths_m(&self, arm: &ArmConfig, pressures_bar: &[f64; 6]) -> [f64; 6] {
        std::array::from_fn(|j| self.rest_length_m(&arm.segments[j / 3], pressures_bar[j]))
    }
}

impl RobotinoConfig {
    /// The TCP pose (as in the state) with the base at `base_pose` and every
    /// bellow at rest at `pressures_bar`: the static kinematics, what the
    /// simulator converges to when the pressures are held.
    pub fn tcp_pose_at_rest(
        &self,
        base_pose: [f64; 3],
        pressures_bar: &[f64; 6],
    ) -> Result<[f64; 6], KinematicsError> {
        let lengths = self.pneumatics.rest_lengths_m(&self.arm, pressures_bar);
        self.arm.tcp_pose(base_pose, &lengths)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn wrap_angle_maps_to_half_open_interval() {
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(-3.0 * PI + 1e-9) - (-PI + 1e-9)).abs() < 1e-12);
        assert_eq!(wrap_angle(0.25), 0.25);
        assert!((wrap_angle(2.0 * PI + 0.25) - 0.25).abs() < 1e-15);
        assert!((wrap_angle(-0.25 - 4.0 * PI) + 0.25).abs() < 1e-14);
        for k in -50..50 {
            let w = wrap_angle(0.37 * k as f64);
            assert!(w > -PI && w <= PI);
        }
    }

    #[test]
    fn zyx_euler_inverts_nalgebra_from_euler_angles() {
        for &(roll, pitch, yaw) in &[
            (0.1, 0.2, 0.3),
            (-1.2, 0.7, 2.9),
            (3.0, -1.4, -3.1),
            (0.0, 0.0, -2.0),
        ] {
            // nalgebra: R = R_z(yaw) · R_y(pitch) · R_x(roll).
            let r = Rotation3::from_euler_angles(roll, pitch, yaw);
            let explicit = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
                * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
                * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
            assert!((r.matrix() - explicit.matrix()).abs().max() < 1e-15);
            let [r2, p2, y2] = zyx_euler_rad(&r);
            assert!((r2 - roll).abs() < 1e-12, "{r2} vs {roll}");
            assert!((p2 - pitch).abs() < 1e-12);
            assert!((y2 - yaw).abs() < 1e-12);
        }
    }

    #[test]
    fn series_and_closed_form_agree_at_the_threshold() {
        let ell = 0.15;
        for phi in [0.0, 1.0, -2.5] {
            let below = ArcParams {
                arc_length_m: ell,
                curvature_per_m: 0.999_999 * SMALL_BEND_RAD / ell,
                bending_plane_rad: phi,
            };
            let above = ArcParams {
                curvature_per_m: 1.000_001 * SMALL_BEND_RAD / ell,
                ..below
            };
            let (a, b) = (below.base_from_tip(), above.base_from_tip());
            // The two differ by the change of κ (2e-12 rad of bend, 1.5e-13 m
            // of radial offset) plus the rounding of (1 − cos θ)/κ, ~1e-11 m.
            assert!((a.translation.vector - b.translation.vector).norm() < 5e-11);
            assert!((a.rotation.matrix() - b.rotation.matrix()).abs().max() < 1e-11);
        }
        let straight = ArcParams {
            arc_length_m: ell,
            curvature_per_m: 0.0,
            bending_plane_rad: 0.3,
        }
        .base_from_tip();
        assert_eq!(straight.translation.vector, Vector3::new(0.0, 0.0, ell));
    }

    #[test]
    fn the_arm_bends_towards_the_shortest_bellow() {
        let seg = SegmentConfig::default();
        // Bellow 1 (β = 0) shortest: the tip moves to +x.
        let arc = seg.arc_from_lengths([0.13, 0.15, 0.15]).unwrap();
        assert!(arc.bending_plane_rad.abs() < 1e-12);
        assert!(arc.base_from_tip().translation.x > 0.0);
        // Bellow 1 longest: towards −x, φ = π.
        let arc = seg.arc_from_lengths([0.17, 0.15, 0.15]).unwrap();
        assert!(wrap_angle(arc.bending_plane_rad - PI).abs() < 1e-12);
        assert!(arc.base_from_tip().translation.x < 0.0);
    }

    #[test]
    fn kinematics_rejects_bad_inputs() {
        let seg = SegmentConfig::default();
        assert_eq!(
            seg.arc_from_lengths([0.1, -0.1, 0.1]),
            Err(KinematicsError::InvalidLength {
                index: 1,
                value: -0.1
            })
        );
        let arm = ArmConfig::default();
        let mut l = [0.15; 6];
        l[4] = f64::NAN;
        assert!(matches!(
            arm.arcs(&l),
            Err(KinematicsError::InvalidLength { index: 4, .. })
        ));
        let too_bent = ArcParams {
            arc_length_m: 0.1,
            curvature_per_m: 25.0,
            bending_plane_rad: 0.0,
        };
        assert!(seg.lengths_from_arc(&too_bent).is_err());
        assert!(ArcParams::from_tip_position([0.0, 0.0, -0.1]).is_err());
        assert!(ArcParams::from_tip_position([f64::NAN, 0.0, 0.1]).is_err());
        let p = PneumaticsConfig::default();
        assert!(p.pressure_for_rest_length(&seg, 0.139).is_err());
        assert!(p.pressure_for_rest_length(&seg, 0.183).is_err());
    }

    #[test]
    fn pressure_for_rest_length_inverts_rest_length() {
        let p = PneumaticsConfig::default();
        let seg = &ArmConfig::default().segments[1];
        for i in 0..=30 {
            let bar = 1.5 * i as f64 / 30.0;
            let l = p.rest_length_m(seg, bar);
            let back = p.pressure_for_rest_length(seg, l).unwrap();
            assert!((back - bar).abs() < 1e-12, "{bar} -> {l} -> {back}");
        }
    }
}
