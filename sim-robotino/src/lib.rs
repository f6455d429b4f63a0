//! Festo Robotino XT simulator: an omni-directional base carrying a
//! two-segment pneumatic continuum arm, as specified in
//! `specs/simulators.md` section 2 (the paper's §III-B task).
//!
//! # State, action, period
//!
//! **State and observation (9):** `(x_b, y_b, θ_b, x, y, z, roll, pitch,
//! yaw)`: the base pose in the world, then the TCP position in the world and
//! the ZYX Euler angles of `R_world_tcp · R_base_mountᵀ` (a straight arm
//! reads `(0, 0, θ_b)`). Angles are wrapped to (−π, π]. Indices in
//! [`state_index`], names in [`STATE_NAMES`].
//!
//! **Action (9):** `(v_x, v_y, ω_z)`, the base command in the robot frame
//! (clipped to ±0.10 m/s, ±0.10 m/s, ±0.30 rad/s), then six pressure
//! changes Δp (±0.3 bar) added to the bellows' set-points, segment 1 first.
//! Names in [`ACTION_NAMES`].
//!
//! **Period** Δt = 0.5 s (tracking at 2 Hz), internal step h = 5 ms.
//!
//! **Hidden state** (in [`RobotinoState`], never in the observation): the
//! base velocities (3), pressure set-points p_ref, pressures p and bellow
//! lengths l (6 each; with hysteresis on, also the play-operator outputs).
//!
//! # Units
//!
//! SI: metres, seconds, radians, m/s, rad/s. Pressures are gauge pressures
//! in **bar**. Fixed angles of the geometry in the configuration are in
//! degrees and named `_deg`. Names carry their unit (`dt_secs`,
//! `bellow_distance_m`).
//!
//! # Frames
//!
//! * `world`: fixed, z up, the floor at z = 0.
//! * `base`: on the floor under the base centre, x forward, y left, z up;
//!   `world_from_base = Trans(x_b, y_b, 0) · R_z(θ_b)`
//!   ([`kinematics::world_from_base`]).
//! * `mount`: the arm's root; `base_from_mount = Trans(0.15, 0, 0.42) ·
//!   R_y(135°) · R_z(180°)` (our assumption; no published dimensions). Its z
//!   axis is the straight arm's direction, forward and 45° down
//!   ([`ArmConfig::base_from_mount`]).
//! * `tip1`, `tip2`: the ends of segments 1 and 2, each frame the previous
//!   one moved along a constant-curvature arc: `mount_from_tip1`,
//!   `tip1_from_tip2` ([`ArcParams::base_from_tip`]).
//! * `tcp`: `tip2_from_tcp = Trans_z(0.10)` (wrist and Fin-Ray gripper).
//!
//! `world_from_tcp = world_from_base · base_from_mount · mount_from_tip1 ·
//! tip1_from_tip2 · tip2_from_tcp` ([`ArmConfig::world_from_tcp`]).
//!
//! # Model
//!
//! Every sub-step (h = 5 ms):
//!
//! * **Base**: the clipped command, multiplied per control step and axis by
//!   `1 + ε`, ε ~ N(0, 0.03²) (wheel slip), drives an exact first-order
//!   velocity response (τ_b = 0.1 s); the pose advances with the sub-step's
//!   mean velocity rotated by the midpoint heading.
//! * **Pneumatics**: `p_ref ← clip(p_ref + Δp, 0, 1.5)` once per control
//!   step; then `p ← clip(p_ref + (p − p_ref)·e^{−h/τ_p} + N(0, 0.002²), 0,
//!   1.5)`; the length lag `dl/dt = (l_eq(p) − l)/τ_l` is solved exactly for
//!   an `l_eq(p)` moving linearly over the sub-step between its values at
//!   the old and new pressure; `l_eq(p) = L0 (1 + 0.3 f(p/1.5))`,
//!   `f(x) = (1 − e^{−1.2x})/(1 − e^{−1.2})`. Optional play-operator
//!   hysteresis (±1.5 mm, off by default).
//! * **Kinematics**: constant curvature per segment (Webster & Jones 2010),
//!   see [`kinematics`].
//!
//! Observations add tracking noise (base 3 mm and 0.005 rad, TCP 5 mm and
//! 0.0175 rad). All randomness comes from one ChaCha8 stream reseeded by
//! [`Robotino::reset`]; the order of draws is documented on [`Robotino`].
//!
//! Useful numbers (default config, checked in the tests): s₀ = (0, 0, 0,
//! 0.421, 0, 0.149, 0, 0, 0); the arm (mount to TCP) is 0.36 m long at 0 bar
//! and 0.438 m at 1.5 bar; each segment bends at most 0.2·L0/d ≈ 40°; a
//! +0.3 bar step on one bellow of segment 1 moves the TCP 49.8 mm, then
//! 1.9 mm the next step (noise-free: the pressure noise alone moves it
//! ~2 mm a step); with the base held at the start the arm misses the mug by
//! 0.326 m at best; the initial cost for the mug is 1.885 of 2.
//!
//! The task ([`TaskCost`]): `c = c_wide + c_peak` on the TCP pose error to
//! the mug or the watering-can handle ([`Target`], with a witness base pose
//! and pressures that reach it).
//!
//! Every constant is a field of [`RobotinoConfig`]; its `Default` is the
//! specification.
//!
//! # Dependencies
//!
//! The simulation modules do no I/O; [`plant`] adapts them to `bus::Plant`
//! for the `sim-robotino` binary, and [`paths`] renders path plots
//! (`sim-robotino plot`, which `lab` calls after every episode).
//! [`resolve`] checks the Robotino's settings in an experiment against the
//! experiment (`sim-robotino resolve`, the plant's side of `lab`'s
//! contract, see `plant_spec::contract`). The API
//! maps onto `bus::Plant`: [`Robotino::reset`]`(seed)` → observation,
//! [`Robotino::step`]`(action)` → observation and applied action,
//! [`Robotino::action_bounds`], [`Robotino::dt_secs`], dims 9 / 9;
//! [`TaskCost::evaluate_slice`] is a `bus::CostFn`.
//!
//! ```
//! use sim_robotino::{Robotino, RobotinoConfig, TaskCost};
//!
//! let config = RobotinoConfig::default();
//! let cost = TaskCost::new(&config);
//! let mut robot = Robotino::new(config, 7)?;
//! let x0 = robot.reset(7)?;
//! assert!((cost.evaluate(&x0) - 1.885).abs() < 0.02); // noisy observation
//! let out = robot.step(&[0.5, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])?;
//! assert_eq!(out.applied_action[0], 0.1); // clipped
//! assert!(robot.true_state().pressures_bar[0] > 0.55);
//! # Ok::<(), sim_robotino::RobotinoError>(())
//! ```

pub mod config;
pub mod cost;
pub mod error;
pub mod kinematics;
pub mod paths;
pub mod plant;
pub mod resolve;
pub mod robotino;

pub use config::{
    ArmConfig, BaseConfig, CostConfig, HysteresisConfig, InitialConfig, PneumaticsConfig,
    RobotinoConfig, SegmentConfig, Target, TargetId, TargetsConfig, TrackingNoiseConfig,
    MAX_SUBSTEPS_PER_STEP,
};
pub use cost::TaskCost;
pub use error::{ConfigError, KinematicsError, RobotinoError};
pub use kinematics::{wrap_angle, zyx_euler_rad, ArcParams, SMALL_BEND_RAD};
pub use paths::{plot_episode_paths, plot_rollouts, PathPlotError, PathPlots};
pub use plant::{episode_seed, RobotinoPlant};
pub use resolve::{resolve, resolve_output};
pub use robotino::{
    Robotino, RobotinoState, StepResult, ACTION_DIM, ACTION_NAMES, BELLOWS, STATE_DIM, STATE_NAMES,
};

/// Indices into the 9-D state.
pub mod state_index {
    /// Base x in the world, metres.
    pub const X_B: usize = 0;
    /// Base y in the world, metres.
    pub const Y_B: usize = 1;
    /// Base heading θ_b, radians.
    pub const THETA_B: usize = 2;
    /// TCP x in the world, metres.
    pub const X: usize = 3;
    /// TCP y in the world, metres.
    pub const Y: usize = 4;
    /// TCP z in the world, metres.
    pub const Z: usize = 5;
    /// TCP roll, radians.
    pub const ROLL: usize = 6;
    /// TCP pitch, radians.
    pub const PITCH: usize = 7;
    /// TCP yaw, radians.
    pub const YAW: usize = 8;
    /// The angular components, wrapped to (−π, π].
    pub const ANGLES: [usize; 4] = [THETA_B, ROLL, PITCH, YAW];
}

#[cfg(test)]
mod spec_tests;
