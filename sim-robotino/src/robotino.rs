//! The stateful, seeded simulator: base and pneumatic dynamics integrated
//! over sub-steps, the kinematics, clipping and tracking noise.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::RobotinoConfig;
use crate::error::{KinematicsError, RobotinoError};
use crate::kinematics::wrap_angle;
use crate::state_index;

/// Dimension of the state and of the observation:
/// `(x_b, y_b, θ_b, x, y, z, roll, pitch, yaw)`.
pub const STATE_DIM: usize = 9;
/// Dimension of the action: `(v_x, v_y, ω_z, Δp₁ … Δp₆)`.
pub const ACTION_DIM: usize = 9;
/// Number of bellows (two segments of three).
pub const BELLOWS: usize = 6;

/// Names of the state components, in order (for logs and plots).
pub const STATE_NAMES: [&str; STATE_DIM] = [
    "x_b_m",
    "y_b_m",
    "theta_b_rad",
    "x_m",
    "y_m",
    "z_m",
    "roll_rad",
    "pitch_rad",
    "yaw_rad",
];

/// Names of the action components, in order.
pub const ACTION_NAMES: [&str; ACTION_DIM] = [
    "v_x_mps",
    "v_y_mps",
    "omega_z_rad_per_s",
    "dp_1_1_bar",
    "dp_1_2_bar",
    "dp_1_3_bar",
    "dp_2_1_bar",
    "dp_2_2_bar",
    "dp_2_3_bar",
];

/// The full true state, hidden parts included. Bellows are indexed
/// segment 1 first (`0..3`), then segment 2 (`3..6`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotinoState {
    /// `(x_b, y_b, θ_b)` in the world, metres and radians, θ_b in (−π, π].
    pub base_pose: [f64; 3],
    /// `(v_x, v_y, ω_z)` in the robot frame, m/s and rad/s. Hidden.
    pub base_velocity: [f64; 3],
    /// Pressure set-points p_ref, bar. Hidden.
    pub pressure_setpoints_bar: [f64; BELLOWS],
    /// Pressures p, bar. Hidden.
    pub pressures_bar: [f64; BELLOWS],
    /// Bellow lengths l after the length lag, metres. Hidden.
    pub lengths_m: [f64; BELLOWS],
    /// Lengths the kinematics uses: the play-operator output of `lengths_m`
    /// with hysteresis on, equal to `lengths_m` otherwise. Hidden.
    pub effective_lengths_m: [f64; BELLOWS],
}

impl RobotinoState {
    /// The base at rest at `base_pose` and every bellow at rest at
    /// `pressures_bar`: set-point = pressure, length = `l_eq(pressure)`.
    pub fn at_rest(
        config: &RobotinoConfig,
        base_pose: [f64; 3],
        pressures_bar: [f64; BELLOWS],
    ) -> Self {
        let lengths = config
            .pneumatics
            .rest_lengths_m(&config.arm, &pressures_bar);
        let [x, y, theta] = base_pose;
        Self {
            base_pose: [x, y, wrap_angle(theta)],
            base_velocity: [0.0; 3],
            pressure_setpoints_bar: pressures_bar,
            pressures_bar,
            lengths_m: lengths,
            effective_lengths_m: lengths,
        }
    }

    /// The configured initial state ([`crate::InitialConfig`]): s₀.
    pub fn initial(config: &RobotinoConfig) -> Self {
        Self::at_rest(
            config,
            config.initial.base_pose,
            config.initial.pressures_bar,
        )
    }
}

/// What one control step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// Noisy observation at the end of the step, angles in (−π, π].
    pub observation: [f64; STATE_DIM],
    /// The action actually applied, what a rollout must record: the base
    /// command and Δp clipped to the bounds, and for a bellow whose
    /// set-point hit the pressure range the change that remained
    /// (`p_ref_new − p_ref_old`).
    pub applied_action: [f64; ACTION_DIM],
}

/// Per-sub-step constants of the exact first-order updates.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Discretisation {
    substeps: usize,
    h_secs: f64,
    /// `e^{−h/τ_b}`.
    base_decay: f64,
    /// Mean over a sub-step of the decaying part of the base velocity,
    /// relative to its start: `(τ_b/h)(1 − e^{−h/τ_b})`.
    base_mean: f64,
    /// `e^{−h/τ_p}`.
    pressure_decay: f64,
    /// `e^{−h/τ_l}`.
    length_decay: f64,
    /// `(τ_l/h)(1 − e^{−h/τ_l})`, the ramp term of the length update.
    length_ramp: f64,
}

impl Discretisation {
    fn new(config: &RobotinoConfig) -> Self {
        let substeps = config.substeps_per_step();
        let h = config.dt_secs / substeps as f64;
        // τ = 0 gives decay e^{−∞} = 0 and mean 0: an instantaneous response.
        let decay = |tau: f64| (-h / tau).exp();
        let mean = |tau: f64| {
            if tau > 0.0 {
                -(tau / h) * (-h / tau).exp_m1()
            } else {
                0.0
            }
        };
        Self {
            substeps,
            h_secs: h,
            base_decay: decay(config.base.tau_secs),
            base_mean: mean(config.base.tau_secs),
            pressure_decay: decay(config.pneumatics.tau_pressure_secs),
            length_decay: decay(config.pneumatics.tau_length_secs),
            length_ramp: mean(config.pneumatics.tau_length_secs),
        }
    }
}

/// The Robotino XT with its two-segment arm, driven at 2 Hz.
///
/// Two simulators built with the same config and driven by the same calls
/// with the same seeds return bit-identical results.
///
/// Random draws from the ChaCha8 stream, in order: [`Robotino::reset`] and
/// [`Robotino::reset_to`] reseed it, then draw the observation noise (9,
/// state order). [`Robotino::step`] draws the wheel slip (3: v_x, v_y, ω_z),
/// then the pressure noise of bellow 1 for each of its sub-steps, then of
/// bellow 2, … bellow 6 (6 × n), then the observation noise (9). Every draw
/// is made even when its σ is 0, so the stream does not depend on which
/// noises are on.
#[derive(Debug, Clone)]
pub struct Robotino {
    config: RobotinoConfig,
    discretisation: Discretisation,
    state: RobotinoState,
    rng: ChaCha8Rng,
    steps_taken: usize,
}

impl Robotino {
    /// Validates `config` and builds a simulator reset with `seed`.
    pub fn new(config: RobotinoConfig, seed: u64) -> Result<Self, RobotinoError> {
        config.validate()?;
        let state = RobotinoState::initial(&config);
        let mut robotino = Self {
            discretisation: Discretisation::new(&config),
            config,
            state,
            rng: ChaCha8Rng::seed_from_u64(seed),
            steps_taken: 0,
        };
        robotino.reset(seed)?;
        Ok(robotino)
    }

    /// Restarts the noise stream from `seed`, puts the robot at the
    /// configured initial state s₀, zeroes the step counter and returns a
    /// noisy observation. Maps onto `bus::Plant::reset`.
    pub fn reset(&mut self, seed: u64) -> Result<[f64; STATE_DIM], RobotinoError> {
        self.reset_to(seed, RobotinoState::initial(&self.config))
    }

    /// Like [`Robotino::reset`] from an arbitrary true state (for tests and
    /// scripted experiments). The state must be finite, with pressures and
    /// set-points within the pressure range and positive lengths; θ_b is
    /// wrapped to (−π, π].
    pub fn reset_to(
        &mut self,
        seed: u64,
        state: RobotinoState,
    ) -> Result<[f64; STATE_DIM], RobotinoError> {
        self.check_state(&state)?;
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.state = state;
        self.state.base_pose[2] = wrap_angle(state.base_pose[2]);
        self.steps_taken = 0;
        self.observe()
    }

    /// Applies `action` (clipped to [`Robotino::action_bounds`]) for one
    /// control period and returns the noisy observation and the applied
    /// action. Maps onto `bus::Plant::step`. An action of the wrong length
    /// or with a non-finite component is rejected and the simulator is
    /// unchanged.
    pub fn step(&mut self, action: &[f64]) -> Result<StepResult, RobotinoError> {
        let clipped = self.clip_action(action)?;
        let mut applied_action = clipped;

        let pn = &self.config.pneumatics;
        for j in 0..BELLOWS {
            let old = self.state.pressure_setpoints_bar[j];
            let wanted = old + clipped[3 + j];
            let new = wanted.clamp(pn.min_pressure_bar, pn.max_pressure_bar);
            if new != wanted {
                applied_action[3 + j] = new - old;
            }
            self.state.pressure_setpoints_bar[j] = new;
        }

        let mut command = [0.0; 3];
        for (c, &u) in command.iter_mut().zip(&clipped[..3]) {
            let slip: f64 = self.rng.sample(StandardNormal);
            *c = u * (1.0 + self.config.base.slip_std * slip);
        }

        // Base and bellows do not interact within a step: each runs its
        // sub-steps on its own.
        self.advance_base(command);
        for j in 0..BELLOWS {
            self.advance_bellow(j);
        }
        self.state.base_pose[2] = wrap_angle(self.state.base_pose[2]);
        self.steps_taken += 1;
        Ok(StepResult {
            observation: self.observe()?,
            applied_action,
        })
    }

    /// The action [`Robotino::step`] would clip `action` to, or an error if
    /// it has the wrong length or a non-finite component.
    pub fn clip_action(&self, action: &[f64]) -> Result<[f64; ACTION_DIM], RobotinoError> {
        if action.len() != ACTION_DIM {
            return Err(RobotinoError::ActionDimension {
                expected: ACTION_DIM,
                got: action.len(),
            });
        }
        let bounds = self.action_bounds();
        let mut out = [0.0; ACTION_DIM];
        for (index, ((o, &u), (lo, hi))) in out.iter_mut().zip(action).zip(bounds).enumerate() {
            if !u.is_finite() {
                return Err(RobotinoError::NonFiniteAction { index, value: u });
            }
            *o = u.clamp(lo, hi);
        }
        Ok(out)
    }

    /// `(low, high)` of each action component: `±max_vx_mps`, `±max_vy_mps`,
    /// `±max_omega_rad_per_s`, then `±max_delta_bar` six times; by default
    /// ±0.1 m/s, ±0.1 m/s, ±0.3 rad/s, ±0.3 bar.
    pub fn action_bounds(&self) -> [(f64, f64); ACTION_DIM] {
        let b = &self.config.base;
        let dp = self.config.pneumatics.max_delta_bar;
        let mut out = [(-dp, dp); ACTION_DIM];
        out[0] = (-b.max_vx_mps, b.max_vx_mps);
        out[1] = (-b.max_vy_mps, b.max_vy_mps);
        out[2] = (-b.max_omega_rad_per_s, b.max_omega_rad_per_s);
        out
    }

    /// The noise-free observation of the current state: base pose and TCP
    /// pose, angles in (−π, π].
    pub fn true_observation(&self) -> Result<[f64; STATE_DIM], KinematicsError> {
        let tcp = self
            .config
            .arm
            .tcp_pose(self.state.base_pose, &self.state.effective_lengths_m)?;
        let [xb, yb, thb] = self.state.base_pose;
        let [x, y, z, roll, pitch, yaw] = tcp;
        Ok([xb, yb, thb, x, y, z, roll, pitch, yaw])
    }

    /// The full true state, hidden parts included.
    pub fn true_state(&self) -> &RobotinoState {
        &self.state
    }

    /// Control steps since the last reset.
    pub fn steps_taken(&self) -> usize {
        self.steps_taken
    }

    /// Simulated time since the last reset, seconds.
    pub fn t_secs(&self) -> f64 {
        self.steps_taken as f64 * self.config.dt_secs
    }

    /// The (validated) configuration.
    pub fn config(&self) -> &RobotinoConfig {
        &self.config
    }

    /// State (and observation) dimension, 9.
    pub fn state_dim(&self) -> usize {
        STATE_DIM
    }

    /// Action dimension, 9.
    pub fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    /// Control period in seconds, 0.5 by default.
    pub fn dt_secs(&self) -> f64 {
        self.config.dt_secs
    }

    /// Internal sub-step in seconds actually used (`dt_secs / n`), 0.005 by
    /// default.
    pub fn substep_secs(&self) -> f64 {
        self.discretisation.h_secs
    }

    /// The base over one control period: per sub-step an exact first-order
    /// velocity response towards `command`, the pose advanced with the
    /// sub-step's mean velocity rotated by the midpoint heading.
    fn advance_base(&mut self, command: [f64; 3]) {
        let d = &self.discretisation;
        let s = &mut self.state;
        let h = d.h_secs;
        for _ in 0..d.substeps {
            let mut mean = [0.0; 3];
            for ((v, m), c) in s.base_velocity.iter_mut().zip(&mut mean).zip(command) {
                *m = c + (*v - c) * d.base_mean;
                *v = c + (*v - c) * d.base_decay;
            }
            let [vx, vy, omega] = mean;
            let (sin, cos) = (s.base_pose[2] + 0.5 * omega * h).sin_cos();
            s.base_pose[0] += h * (cos * vx - sin * vy);
            s.base_pose[1] += h * (sin * vx + cos * vy);
            s.base_pose[2] += h * omega;
        }
    }

    /// Bellow `j` over one control period: per sub-step the exact pressure
    /// lag towards the set-point plus noise, clipped; the exact length lag
    /// for a static length `l_eq(p)` moving linearly over the sub-step from
    /// its value at the old pressure to its value at the new one; the play
    /// operator if enabled.
    fn advance_bellow(&mut self, j: usize) {
        let d = &self.discretisation;
        let pn = &self.config.pneumatics;
        let segment = &self.config.arm.segments[j / 3];
        let s = &mut self.state;
        let play = pn.hysteresis.enabled.then_some(pn.hysteresis.half_width_m);
        let p_ref = s.pressure_setpoints_bar[j];
        let (mut p, mut l, mut y) = (s.pressures_bar[j], s.lengths_m[j], s.effective_lengths_m[j]);
        let mut l_eq_old = pn.rest_length_m(segment, p);
        for _ in 0..d.substeps {
            let noise: f64 = self.rng.sample(StandardNormal);
            p = (p_ref + (p - p_ref) * d.pressure_decay + pn.pressure_noise_std_bar * noise)
                .clamp(pn.min_pressure_bar, pn.max_pressure_bar);
            let l_eq_new = pn.rest_length_m(segment, p);
            l = l_eq_new + (l - l_eq_old) * d.length_decay - (l_eq_new - l_eq_old) * d.length_ramp;
            l_eq_old = l_eq_new;
            y = match play {
                Some(w) => y.clamp(l - w, l + w),
                None => l,
            };
        }
        s.pressures_bar[j] = p;
        s.lengths_m[j] = l;
        s.effective_lengths_m[j] = y;
    }

    fn observe(&mut self) -> Result<[f64; STATE_DIM], RobotinoError> {
        let mut x = self.true_observation()?;
        for (xi, sd) in x.iter_mut().zip(self.config.tracking.std_devs()) {
            let n: f64 = self.rng.sample(StandardNormal);
            *xi += sd * n;
        }
        for i in state_index::ANGLES {
            x[i] = wrap_angle(x[i]);
        }
        Ok(x)
    }

    fn check_state(&self, state: &RobotinoState) -> Result<(), RobotinoError> {
        let invalid = |field: String, value: f64, reason| RobotinoError::InvalidState {
            field,
            value,
            reason,
        };
        let finite = |name: &str, values: &[f64]| {
            values.iter().enumerate().try_for_each(|(i, &v)| {
                if v.is_finite() {
                    Ok(())
                } else {
                    Err(invalid(format!("{name}[{i}]"), v, "not finite"))
                }
            })
        };
        finite("base_pose", &state.base_pose)?;
        finite("base_velocity", &state.base_velocity)?;
        let pn = &self.config.pneumatics;
        for (name, values) in [
            ("pressure_setpoints_bar", &state.pressure_setpoints_bar),
            ("pressures_bar", &state.pressures_bar),
        ] {
            finite(name, values)?;
            for (i, &p) in values.iter().enumerate() {
                if !(pn.min_pressure_bar..=pn.max_pressure_bar).contains(&p) {
                    return Err(invalid(
                        format!("{name}[{i}]"),
                        p,
                        "outside the pressure range",
                    ));
                }
            }
        }
        for (name, values) in [
            ("lengths_m", &state.lengths_m),
            ("effective_lengths_m", &state.effective_lengths_m),
        ] {
            finite(name, values)?;
            for (i, &l) in values.iter().enumerate() {
                if l <= 0.0 {
                    return Err(invalid(format!("{name}[{i}]"), l, "must be positive"));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_clips_and_reports_the_applied_action() {
        let mut r = Robotino::new(RobotinoConfig::default(), 3).unwrap();
        let out = r
            .step(&[0.5, -0.05, -1.0, 0.3, -0.7, 0.1, 0.0, 0.2, -0.3])
            .unwrap();
        assert_eq!(
            out.applied_action,
            [0.1, -0.05, -0.3, 0.3, -0.3, 0.1, 0.0, 0.2, -0.3]
        );
        // Set-points start at 0.3 bar: −0.3 reaches 0 exactly, so nothing
        // more is clipped.
        assert_eq!(
            r.true_state().pressure_setpoints_bar,
            [0.6, 0.0, 0.4, 0.3, 0.5, 0.0]
        );
        // A further −0.3 on bellow 2 is absorbed by the pressure floor, and
        // +0.3 on bellow 1 applies only what is left below 1.5 bar.
        for _ in 0..3 {
            r.step(&[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
                .unwrap();
        }
        let out = r
            .step(&[0.0, 0.0, 0.0, 0.3, -0.3, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
        assert_eq!(r.true_state().pressure_setpoints_bar[0], 1.5);
        assert!((out.applied_action[3] - 0.0).abs() < 1e-15);
        assert_eq!(out.applied_action[4], 0.0);
        assert_eq!(r.steps_taken(), 5);
        assert_eq!(r.t_secs(), 2.5);
    }

    #[test]
    fn bad_actions_are_rejected_and_leave_the_state_alone() {
        let mut r = Robotino::new(RobotinoConfig::default(), 3).unwrap();
        let before = *r.true_state();
        assert_eq!(
            r.step(&[0.0; 8]).unwrap_err(),
            RobotinoError::ActionDimension {
                expected: 9,
                got: 8
            }
        );
        let mut u = [0.0; 9];
        u[5] = f64::NAN;
        assert!(matches!(
            r.step(&u),
            Err(RobotinoError::NonFiniteAction { index: 5, .. })
        ));
        assert_eq!(r.true_state(), &before);
        assert_eq!(r.steps_taken(), 0);
    }

    #[test]
    fn plant_facing_numbers() {
        let r = Robotino::new(RobotinoConfig::default(), 0).unwrap();
        assert_eq!((r.state_dim(), r.action_dim()), (9, 9));
        assert_eq!(r.dt_secs(), 0.5);
        assert!((r.substep_secs() - 0.005).abs() < 1e-18);
        let b = r.action_bounds();
        assert_eq!(b[0], (-0.1, 0.1));
        assert_eq!(b[1], (-0.1, 0.1));
        assert_eq!(b[2], (-0.3, 0.3));
        for bound in &b[3..] {
            assert_eq!(*bound, (-0.3, 0.3));
        }
    }

    #[test]
    fn reset_to_validates_the_state() {
        let config = RobotinoConfig::default();
        let mut r = Robotino::new(config.clone(), 0).unwrap();
        let mut s = RobotinoState::initial(&config);
        s.pressures_bar[2] = 1.7;
        assert!(matches!(
            r.reset_to(0, s),
            Err(RobotinoError::InvalidState { ref field, .. }) if field == "pressures_bar[2]"
        ));
        let mut s = RobotinoState::initial(&config);
        s.effective_lengths_m[5] = 0.0;
        assert!(matches!(
            r.reset_to(0, s),
            Err(RobotinoError::InvalidState { ref field, .. }) if field == "effective_lengths_m[5]"
        ));
        let mut s = RobotinoState::initial(&config);
        s.base_pose[2] = 7.0;
        r.reset_to(0, s).unwrap();
        assert!((r.true_state().base_pose[2] - (7.0 - std::f64::consts::TAU)).abs() < 1e-15);
    }
}
