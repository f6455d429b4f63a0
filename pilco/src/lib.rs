//! The mathematics of PILCO Lab, free of I/O.
//!
//! * [`gp`]: Gaussian-process dynamics models with an SE-ARD kernel and a
//!   zero, identity or linear (`A x + b`) prior mean; training by marginal
//!   likelihood; prediction at deterministic and at Gaussian-distributed
//!   inputs (moment matching) with analytic derivatives.
//! * [`optim`]: a BFGS quasi-Newton minimiser with a Wolfe line search, used
//!   for hyperparameter training and policy search.
//! * [`squash`] and [`cost`]: the sine saturation and saturating costs, moment
//!   matched at Gaussian inputs.
//!
//! # Conventions
//!
//! * Matrices are [`faer::Mat<f64>`]. A Gaussian input is `N(mu, sigma)`
//!   with `mu` of length `D` and `sigma` a symmetric `D x D` matrix.
//! * Jacobians are matrices whose rows index the column-major `vec` of the
//!   output and whose columns index the column-major `vec` of the input, as
//!   in PILCO MATLAB: `dS/dSigma` of an `E x E` output is `E^2 x D^2`.
//! * Derivatives with respect to a covariance are symmetrised:
//!   column `(k, l)` equals column `(l, k)`, and contracting with `vec(dSigma)`
//!   of a symmetric perturbation gives the directional derivative.
//! * `V = Sigma^-1 Cov[x, f(x)]` is reported alongside the input-output
//!   covariance, as PILCO propagates it.

pub mod adjoint;
pub mod controller;
pub mod cost;
pub mod gp;
pub mod linalg;
pub mod optim;
pub mod policy_search;
mod pool;
pub mod propagate;
pub mod simd;
pub mod squash;
mod threads;
