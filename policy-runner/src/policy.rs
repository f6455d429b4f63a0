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
//! The wire carries the RBF network as weights ([`ControllerParams`]):
//! `a_e(x) = Σ_i w_ie exp(-½ Σ_d (x_d - c_id)² / ℓ_ed²)` with
//! `ℓ_ed = exp(log_lengthscales[e][d])`. Pilco's network is PILCO's `congp`,
//! whose weights are `β_e = (K_e + σ_n² I)^-1 y_e` for pseudo targets `y_e`;
//! the runner rebuilds `y_e = (K_e + σ_n² I) w_e` ([`rbf_targets`]), and the
//! learner publishes `w_e = β_e`. A unit test checks the result against the
//! wire formula.

use bus::{ActionBounds, ControllerParams, EpisodeMode, PolicyMsg};
use faer::Mat;
use pilco::controller::{
    rbf, Controller, ControllerError, LinearController, RbfController, Squashed,
};
use pilco::gp::se_ard;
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
    /// The controller could not be built or evaluated.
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

/// Pseudo targets of PILCO's RBF network (`congp`) whose weights are `w`:
/// the network is `π_a(x) = Σ_i β_ai k_a(x, c_i)` with
/// `β_a = (K_a + σ_n² I)^-1 y_a`, so the targets of weights `β_a = w_a` are
/// `y_a = (K_a + σ_n² I) w_a` (`σ_f = 1`, `σ_n = 0.01` fixed).
pub fn rbf_targets(
    centres: &[Vec<f64>],
    weights: &[Vec<f64>],
    log_lengthscales: &[Vec<f64>],
) -> Mat<f64> {
    let nc = centres.len();
    let f = log_lengthscales.len();
    let sf2 = rbf::SIGNAL_STD * rbf::SIGNAL_STD;
    let sn2 = rbf::NOISE_STD * rbf::NOISE_STD;
    let mut y = Mat::<f64>::zeros(nc, f);
    for (a, log_ls) in log_lengthscales.iter().enumerate() {
        let inv_lsq: Vec<f64> = log_ls.iter().map(|l| (-2.0 * l).exp()).collect();
        for i in 0..nc {
            let mut acc = sn2 * weights[i][a];
            for j in 0..nc {
                acc += se_ard(&centres[i], &centres[j], &inv_lsq, sf2) * weights[j][a];
            }
            y[(i, a)] = acc;
        }
    }
    y
}

/// The (squashed) controller of wire parameters. Shapes must have been
/// validated ([`bus::Message::validate`]).
pub fn controller_from_params(
    params: &ControllerParams,
    u_max: &[f64],
) -> Result<Option<WireController>, ControllerError> {
    let rows = |m: &[Vec<f64>]| {
        let cols = m.first().map_or(0, Vec::len);
        Mat::from_fn(m.len(), cols, |i, j| m[i][j])
    };
    match params {
        ControllerParams::Random { .. } => Ok(None),
        ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales,
        } => {
            let targets = rbf_targets(centres, weights, log_lengthscales);
            let ctrl = RbfController::new(rows(centres), targets, rows(log_lengthscales))?;
            Ok(Some(WireController::Rbf(Squashed::new(
                ctrl,
                u_max.to_vec(),
            )?)))
        }
        ControllerParams::Linear { w, b } => {
            let ctrl = LinearController::new(rows(w), b.clone())?;
            Ok(Some(WireController::Linear(Squashed::new(
                ctrl,
                u_max.to_vec(),
            )?)))
        }
    }
}

/// A squashed pilco controller built from wire parameters.
#[derive(Debug, Clone)]
pub enum WireController {
    /// Squashed RBF network.
    Rbf(Squashed<RbfController>),
    /// Squashed linear controller.
    Linear(Squashed<LinearController>),
}

impl WireController {
    /// The action at a deterministic state.
    pub fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        match self {
            WireController::Rbf(c) => c.action(x),
            WireController::Linear(c) => c.action(x),
        }
    }

    /// State dimension.
    pub fn state_dim(&self) -> usize {
        match self {
            WireController::Rbf(c) => c.state_dim(),
            WireController::Linear(c) => c.state_dim(),
        }
    }
}

#[derive(Debug, Clone)]
enum Kind {
    Random { bounds: ActionBounds, seed: u64 },
    Controller(Box<WireController>),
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
        match controller_from_params(&msg.controller, &msg.u_max) {
            Ok(Some(ctrl)) => Ok(EpisodePolicy {
                version,
                kind: Kind::Controller(Box::new(ctrl)),
            }),
            Ok(None) => Ok(random(ActionBounds::symmetric(&msg.u_max))),
            Err(source) => Err(PolicyError::Controller { version, source }),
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
        // Through pseudo targets and a Cholesky solve: agreement to round-off
        // amplified by cond(K + 1e-4 I) (about 1e4 here).
        assert!((u[0] - expected).abs() < 1e-9, "{u:?} vs {expected}");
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
