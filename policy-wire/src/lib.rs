//! The wire form of a policy ([`bus::PolicyMsg`], [`bus::ControllerParams`])
//! and pilco's squashed controllers: the one conversion, both ways.
//!
//! The learner turns the controller it optimised into a policy message
//! ([`Controller::to_policy`]); the policy runner turns the message back
//! into the controller it evaluates ([`Controller::from_policy`]); the
//! learner does the same for a warm start from a logged policy (`--from`,
//! `--resume`). Both directions live here and nowhere else, so the policy
//! the runner executes is, by construction, the one the learner published.
//!
//! # The RBF network on the wire
//!
//! `a_e(x) = Σ_i w_ie exp(-½ Σ_d (x_d - c_id)² / ℓ_ed²)` with
//! `ℓ_ed = exp(log_lengthscales[e][d])`, squashed by PILCO's sine to
//! `[-u_max, u_max]`. Pilco's network is PILCO's `congp`, whose weights are
//! `β_e = (K_e + σ_n² I)⁻¹ y_e` for pseudo targets `y_e`; the wire carries
//! `w_e = β_e`. A controller rebuilt from the wire keeps those weights
//! exactly ([`RbfController::from_weights`]) and gets its pseudo targets
//! (what the optimiser starts from) by the product `y_e = (K_e + σ_n² I)
//! w_e`; nothing is factorised on the way.
//!
//! Depends on `bus` (the message types) and `pilco` (the controllers) only:
//! no transport.

use bus::{ActionBounds, ControllerParams, PolicyMsg};
use faer::Mat;
use pilco::controller::{
    Controller as _, ControllerError, LinearController, RbfController, Squashed,
};
use thiserror::Error;

/// Why wire parameters do not make a controller.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum WireError {
    /// A parameter matrix is empty or ragged.
    #[error("`{name}` is not a non-empty rectangular matrix")]
    NotRectangular {
        /// The parameter's wire name.
        name: &'static str,
    },
    /// A parameter holds NaN or ±∞.
    #[error("`{name}` holds a non-finite value")]
    NonFinite {
        /// The parameter's wire name.
        name: &'static str,
    },
    /// The parameters' shapes disagree with each other or with the bounds.
    #[error("inconsistent shapes: {0}")]
    Shapes(String),
    /// pilco refused the parameters.
    #[error(transparent)]
    Controller(#[from] ControllerError),
}

/// A squashed pilco controller: what the learner optimises and the runner
/// evaluates.
#[derive(Debug, Clone)]
pub enum Controller {
    /// Squashed RBF network.
    Rbf(Squashed<RbfController>),
    /// Squashed linear controller.
    Linear(Squashed<LinearController>),
}

fn rows(m: &Mat<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect())
        .collect()
}

/// A checked wire matrix: non-empty, rectangular, finite.
fn matrix(name: &'static str, m: &[Vec<f64>]) -> Result<Mat<f64>, WireError> {
    let cols = m.first().map_or(0, Vec::len);
    if m.is_empty() || cols == 0 || m.iter().any(|r| r.len() != cols) {
        return Err(WireError::NotRectangular { name });
    }
    if m.iter().flatten().any(|x| !x.is_finite()) {
        return Err(WireError::NonFinite { name });
    }
    Ok(Mat::from_fn(m.len(), cols, |i, j| m[i][j]))
}

impl Controller {
    /// The parameters on the wire: the RBF network's weights `w_e = β_e`,
    /// centres and log length scales; the linear controller's `W`, `b`.
    pub fn to_params(&self) -> ControllerParams {
        match self {
            Controller::Rbf(c) => {
                let rbf = c.inner();
                let nc = rbf.num_centres();
                let f = rbf.action_dim();
                let betas: Vec<Vec<f64>> = (0..f)
                    .map(|a| {
                        rbf.model()
                            .beta(a)
                            .map(<[f64]>::to_vec)
                            .unwrap_or_else(|| vec![0.0; nc])
                    })
                    .collect();
                ControllerParams::Rbf {
                    centres: rows(rbf.centres()),
                    weights: (0..nc)
                        .map(|i| (0..f).map(|a| betas[a][i]).collect())
                        .collect(),
                    log_lengthscales: rows(&rbf.log_lengthscales()),
                }
            }
            Controller::Linear(c) => {
                let lin = c.inner();
                ControllerParams::Linear {
                    w: rows(lin.weights()),
                    b: lin.bias().to_vec(),
                }
            }
        }
    }

    /// The policy message of version `version` for this controller, with
    /// its own squashing bounds.
    pub fn to_policy(&self, version: u64) -> PolicyMsg {
        PolicyMsg {
            version,
            controller: self.to_params(),
            u_max: self.u_max().to_vec(),
        }
    }

    /// The controller of wire parameters, squashed to `u_max`; `None` for
    /// [`ControllerParams::Random`], which has no parameters. Every shape
    /// and value is checked.
    pub fn from_params(
        params: &ControllerParams,
        u_max: &[f64],
    ) -> Result<Option<Self>, WireError> {
        match params {
            ControllerParams::Random { .. } => Ok(None),
            ControllerParams::Linear { w, b } => {
                let w = matrix("w", w)?;
                if w.nrows() != u_max.len() || b.len() != u_max.len() {
                    return Err(WireError::Shapes(format!(
                        "w is {}x{} and b has {} entries, for {} action bounds",
                        w.nrows(),
                        w.ncols(),
                        b.len(),
                        u_max.len()
                    )));
                }
                if b.iter().any(|x| !x.is_finite()) {
                    return Err(WireError::NonFinite { name: "b" });
                }
                let lin = LinearController::new(w, b.clone())?;
                Ok(Some(Controller::Linear(Squashed::new(
                    lin,
                    u_max.to_vec(),
                )?)))
            }
            ControllerParams::Rbf {
                centres,
                weights,
                log_lengthscales,
            } => {
                let c = matrix("centres", centres)?;
                let w = matrix("weights", weights)?;
                let ls = matrix("log_lengthscales", log_lengthscales)?;
                let (nc, d, f) = (c.nrows(), c.ncols(), w.ncols());
                if w.nrows() != nc || ls.nrows() != f || ls.ncols() != d || f != u_max.len() {
                    return Err(WireError::Shapes(format!(
                        "centres {nc}x{d}, weights {}x{f}, log_lengthscales {}x{}, {} action bounds",
                        w.nrows(),
                        ls.nrows(),
                        ls.ncols(),
                        u_max.len()
                    )));
                }
                let rbf = RbfController::from_weights(c, w, ls)?;
                Ok(Some(Controller::Rbf(Squashed::new(rbf, u_max.to_vec())?)))
            }
        }
    }

    /// The controller of a policy message, squashed to the message's own
    /// bounds; `None` for the random policy.
    pub fn from_policy(policy: &PolicyMsg) -> Result<Option<Self>, WireError> {
        Self::from_params(&policy.controller, &policy.u_max)
    }

    /// The squashed action at a deterministic state.
    pub fn action(&self, x: &[f64]) -> Result<Vec<f64>, ControllerError> {
        match self {
            Controller::Rbf(c) => c.action(x),
            Controller::Linear(c) => c.action(x),
        }
    }

    /// State dimension.
    pub fn state_dim(&self) -> usize {
        match self {
            Controller::Rbf(c) => c.state_dim(),
            Controller::Linear(c) => c.state_dim(),
        }
    }

    /// The squashing bounds (one per action).
    pub fn u_max(&self) -> &[f64] {
        match self {
            Controller::Rbf(c) => c.u_max(),
            Controller::Linear(c) => c.u_max(),
        }
    }
}

/// Policy version 0 of every run: uniformly random actions within
/// `[-u_max, u_max]`.
pub fn random_policy(u_max: &[f64]) -> PolicyMsg {
    PolicyMsg {
        version: 0,
        controller: ControllerParams::Random {
            bounds: ActionBounds::symmetric(u_max),
        },
        u_max: u_max.to_vec(),
    }
}

fn shape(c: &ControllerParams) -> Vec<usize> {
    let rows = |m: &[Vec<f64>]| m.iter().map(Vec::len).collect::<Vec<_>>();
    match c {
        ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales,
        } => [rows(centres), rows(weights), rows(log_lengthscales)].concat(),
        ControllerParams::Linear { w, b } => [rows(w), vec![b.len()]].concat(),
        ControllerParams::Random { bounds } => vec![bounds.lower.len(), bounds.upper.len()],
    }
}

/// Every parameter of `c`, in wire order.
fn flat(c: &ControllerParams) -> Vec<f64> {
    let cat = |m: &[Vec<f64>]| m.iter().flatten().copied().collect::<Vec<_>>();
    match c {
        ControllerParams::Rbf {
            centres,
            weights,
            log_lengthscales,
        } => [cat(centres), cat(weights), cat(log_lengthscales)].concat(),
        ControllerParams::Linear { w, b } => [cat(w), b.clone()].concat(),
        ControllerParams::Random { bounds } => {
            [bounds.lower.clone(), bounds.upper.clone()].concat()
        }
    }
}

/// Whether two policies have the same version and bit-identical parameters
/// and bounds.
pub fn same_bits(a: &PolicyMsg, b: &PolicyMsg) -> bool {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    a.version == b.version
        && bits(&a.u_max) == bits(&b.u_max)
        && std::mem::discriminant(&a.controller) == std::mem::discriminant(&b.controller)
        && shape(&a.controller) == shape(&b.controller)
        && bits(&flat(&a.controller)) == bits(&flat(&b.controller))
}

/// Largest absolute difference between two policies' parameters (infinite
/// if their kinds or shapes differ).
pub fn max_abs_diff(a: &ControllerParams, b: &ControllerParams) -> f64 {
    if std::mem::discriminant(a) != std::mem::discriminant(b) || shape(a) != shape(b) {
        return f64::INFINITY;
    }
    flat(a)
        .iter()
        .zip(&flat(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions
    use super::*;

    fn rbf_policy() -> PolicyMsg {
        PolicyMsg {
            version: 3,
            controller: ControllerParams::Rbf {
                centres: vec![vec![10.0, 0.0], vec![90.0, 0.0]],
                weights: vec![vec![1.0], vec![-0.5]],
                log_lengthscales: vec![vec![20f64.ln(), 50f64.ln()]],
            },
            u_max: vec![20.0],
        }
    }

    #[test]
    fn the_wire_weights_survive_a_round_trip_bit_for_bit() {
        let msg = rbf_policy();
        let c = Controller::from_policy(&msg).unwrap().unwrap();
        assert!(same_bits(&c.to_policy(3), &msg));
        let lin = PolicyMsg {
            version: 1,
            controller: ControllerParams::Linear {
                w: vec![vec![0.1, -0.25]],
                b: vec![-1.0],
            },
            u_max: vec![5.0],
        };
        let c = Controller::from_policy(&lin).unwrap().unwrap();
        assert!(same_bits(&c.to_policy(1), &lin));
        assert_eq!(max_abs_diff(&c.to_params(), &lin.controller), 0.0);
    }

    #[test]
    fn random_policy_has_no_controller() {
        let p = random_policy(&[2.0, 3.0]);
        assert_eq!(p.version, 0);
        assert!(Controller::from_policy(&p).unwrap().is_none());
    }

    #[test]
    fn malformed_parameters_name_what_is_wrong() {
        let mut msg = rbf_policy();
        let ControllerParams::Rbf { centres, .. } = &mut msg.controller else {
            unreachable!()
        };
        centres[1] = vec![0.0];
        let err = Controller::from_policy(&msg).unwrap_err();
        assert!(err.to_string().contains("`centres`"), "{err}");

        let mut msg = rbf_policy();
        let ControllerParams::Rbf { weights, .. } = &mut msg.controller else {
            unreachable!()
        };
        weights[0][0] = f64::NAN;
        let err = Controller::from_policy(&msg).unwrap_err();
        assert!(
            err.to_string().contains("`weights` holds a non-finite"),
            "{err}"
        );

        let mut msg = rbf_policy();
        msg.u_max = vec![1.0, 1.0];
        let err = Controller::from_policy(&msg).unwrap_err();
        assert!(err.to_string().contains("2 action bounds"), "{err}");

        let lin = ControllerParams::Linear {
            w: vec![vec![0.1, 0.0]],
            b: vec![1.0, 2.0],
        };
        let err = Controller::from_params(&lin, &[1.0]).unwrap_err();
        assert!(err.to_string().contains("b has 2 entries"), "{err}");
    }
}
