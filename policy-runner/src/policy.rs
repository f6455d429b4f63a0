//! Turning a [`PolicyMsg`] into actions, deterministically.
//!
//! * [`ControllerParams::Random`] (and any episode requested in
//!   [`EpisodeMode::Random`]): uniform actions in the bounds. The action of
//!   step `t` is drawn from ChaCha8 seeded by the episode's seed, stream
//!   `t`, so it depends only on `(seed, t)`: a repeated or re-ordered state
//!   gets the same answer, and a restarted runner answers as the first one
//!   would have.
//! * [`ControllerParams::Rbf`] and [`ControllerParams::Linear`]: pilco's
//!   controller ([`RbfController`], [`LinearController`]) evaluated at the
//!   observed state (no uncertainty), inside [`Squashed`], PILCO's sine
//!   squashing to `[-u_max, u_max]`, `u = u_max (9 sin a + sin 3a) / 8`.
//!
//! The controller is built from the message by [`policy_wire::Controller`],
//! the one conversion the learner uses too (the RBF network's weights are
//! evaluated exactly as published). A unit test checks the result against
//! the wire formula.

use bus::{ActionBounds, ControllerParams, EpisodeMode, PolicyMsg};
use pilco::controller::ControllerError;
use policy_wire::{Controller, WireError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

/// Why a policy could not be built or evaluated.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// The state has the wrong length for the controller.
    #[error("state has {found} entries, the policy of version {version} expects {expected}")]
    StateDimension {
        /// Policy version.
        version: u64,
        /// State dimension of the controller.
        expected: usize,
        /// Length of the state received.
        found: usize,
    },
    /// The message's parameters do not make a controller.
    #[error("policy version {version}: {source}")]
    Wire {
        /// Policy version.
        version: u64,
        /// What is wrong with the parameters.
        #[source]
        source: WireError,
    },
    /// The controller could not be evaluated.
    #[error("controller of policy version {version}: {source}")]
    Controller {
        /// Policy version.
        version: u64,
        /// The controller's error.
        #[source]
        source: ControllerError,
    },
    /// The controller produced a NaN or infinite action.
    #[error("policy version {version} produced a non-finite action {action:?} at state {state:?}")]
    NonFinite {
        /// Policy version.
        version: u64,
        /// The action computed.
        action: Vec<f64>,
        /// The state it was computed at.
        state: Vec<f64>,
    },
}

/// Seed of the runner's random-action stream for an episode seed (the
/// seed contract of [`bus::seed`]).
pub use bus::seed::random_action_seed;

#[derive(Debug, Clone)]
enum Kind {
    Random { bounds: ActionBounds, seed: u64 },
    Controller(Box<Controller>),
}

/// The policy one episode runs with: built from a (validated) [`PolicyMsg`]
/// when the episode starts and kept until it ends.
#[derive(Debug, Clone)]
pub struct EpisodePolicy {
    version: u64,
    kind: Kind,
}

impl EpisodePolicy {
    /// The policy of `msg` for an episode in `mode` with `seed`. Random mode,
    /// or a [`ControllerParams::Random`] policy, gives random actions: within
    /// the random controller's bounds, or within `[-u_max, u_max]`.
    pub fn new(msg: &PolicyMsg, mode: EpisodeMode, seed: u64) -> Result<Self, PolicyError> {
        let version = msg.version;
        let random = |bounds: ActionBounds| EpisodePolicy {
            version,
            kind: Kind::Random {
                bounds,
                seed: random_action_seed(seed),
            },
        };
        match (&msg.controller, mode) {
            (ControllerParams::Random { bounds }, _) => return Ok(random(bounds.clone())),
            (_, EpisodeMode::Random) => return Ok(random(ActionBounds::symmetric(&msg.u_max))),
            _ => {}
        }
        match Controller::from_policy(msg) {
            Ok(Some(ctrl)) => Ok(EpisodePolicy {
                version,
                kind: Kind::Controller(Box::new(ctrl)),
            }),
            Ok(None) => Ok(random(ActionBounds::symmetric(&msg.u_max))),
            Err(source) => Err(PolicyError::Wire { version, source }),
        }
    }

    /// The policy version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Whether actions are random.
    pub fn is_random(&self) -> bool {
        matches!(self.kind, Kind::Random { .. })
    }

    /// The action for `step` at state `x`.
    pub fn action(&self, step: u32, x: &[f64]) -> Result<Vec<f64>, PolicyError> {
        let u = match &self.kind {
            Kind::Random { bounds, seed } => {
                let mut rng = ChaCha8Rng::seed_from_u64(*seed);
                rng.set_stream(u64::from(step));
                bounds
                    .lower
                    .iter()
                    .zip(&bounds.upper)
                    .map(|(&lo, &hi)| if lo < hi { rng.gen_range(lo..hi) } else { lo })
                    .collect()
            }
            Kind::Controller(ctrl) => {
                let d = ctrl.state_dim();
                if x.len() != d {
                    return Err(PolicyError::StateDimension {
                        version: self.version,
                        expected: d,
                        found: x.len(),
                    });
                }
                ctrl.action(x).map_err(|source| PolicyError::Controller {
                    version: self.version,
                    source,
                })?
            }
        };
        if u.iter().all(|v| v.is_finite()) {
            Ok(u)
        } else {
            Err(PolicyError::NonFinite {
                version: self.version,
                action: u,
                state: x.to_vec(),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rbf(version: u64) -> PolicyMsg {
        PolicyMsg {
            version,
            controller: ControllerParams::Rbf {
                centres: vec![vec![10.0, 0.0], vec![90.0, 0.0]],
                weights: vec![vec![1.0], vec![-0.5]],
                log_lengthscales: vec![vec![20f64.ln(), 50f64.ln()]],
            },
            u_max: vec![20.0],
        }
    }

    #[test]
    fn rbf_matches_the_wire_formula() {
        let p = EpisodePolicy::new(&rbf(3), EpisodeMode::Policy, 0).unwrap();
        assert_eq!(p.version(), 3);
        let x = [30.0, 10.0];
        let k = |c: [f64; 2]| {
            (-0.5 * ((x[0] - c[0]).powi(2) / 400.0 + (x[1] - c[1]).powi(2) / 2500.0)).exp()
        };
        let a = 1.0 * k([10.0, 0.0]) - 0.5 * k([90.0, 0.0]);
        let expected = 20.0 * (9.0 * a.sin() + (3.0 * a).sin()) / 8.0;
        let u = p.action(0, &x).unwrap();
        // The published weights are used as they are (no solve): the two
        // sides differ only in the kernel's rounding, a few ulp of 20 V.
        assert!((u[0] - expected).abs() < 1e-13, "{u:?} vs {expected}");
        assert!(p.action(0, &[1.0]).is_err());
    }

    #[test]
    fn linear_is_squashed() {
        let msg = PolicyMsg {
            version: 1,
            controller: ControllerParams::Linear {
                w: vec![vec![0.1, 0.0]],
                b: vec![-1.0],
            },
            u_max: vec![5.0],
        };
        let p = EpisodePolicy::new(&msg, EpisodeMode::Policy, 0).unwrap();
        let a: f64 = 0.1 * 20.0 - 1.0;
        let u = p.action(4, &[20.0, 3.0]).unwrap();
        assert!((u[0] - 5.0 * (9.0 * a.sin() + (3.0 * a).sin()) / 8.0).abs() < 1e-12);
    }

    #[test]
    fn random_actions_depend_only_on_seed_and_step() {
        let msg = PolicyMsg {
            version: 0,
            controller: ControllerParams::Random {
                bounds: ActionBounds::symmetric(&[20.0]),
            },
            u_max: vec![20.0],
        };
        let a = EpisodePolicy::new(&msg, EpisodeMode::Random, 11).unwrap();
        let b = EpisodePolicy::new(&msg, EpisodeMode::Policy, 11).unwrap();
        let c = EpisodePolicy::new(&msg, EpisodeMode::Random, 12).unwrap();
        assert!(a.is_random() && b.is_random());
        let ua: Vec<_> = (0..15).map(|t| a.action(t, &[0.0, 0.0]).unwrap()).collect();
        let ub: Vec<_> = (0..15)
            .rev()
            .map(|t| b.action(t, &[5.0]).unwrap())
            .collect();
        let uc: Vec<_> = (0..15).map(|t| c.action(t, &[0.0, 0.0]).unwrap()).collect();
        assert_eq!(ua, ub.into_iter().rev().collect::<Vec<_>>());
        assert_ne!(ua, uc);
        assert!(ua.iter().all(|u| (-20.0..20.0).contains(&u[0])));
        // Not all equal: the steps draw different values.
        assert!(ua.windows(2).any(|w| w[0] != w[1]));
    }

    #[test]
    fn random_mode_with_a_learned_policy_uses_u_max() {
        let p = EpisodePolicy::new(&rbf(2), EpisodeMode::Random, 5).unwrap();
        assert!(p.is_random());
        let u = p.action(0, &[0.0, 0.0]).unwrap();
        assert!((-20.0..20.0).contains(&u[0]));
    }
}
