//! `lab`, the user's entry point: runs an experiment's processes over Zenoh
//! and writes its results.
//!
//! * [`resolve`]: experiment file + command-line overrides → the resolved
//!   experiment and the plant's configuration.
//! * [`children`]: child processes in their own process groups, stderr
//!   captured, stopped in order, never orphaned.
//! * [`run`]: `lab run` from start to finish (embedded router, liveliness,
//!   progress, results).
//! * [`results`]: `summary.json`, `rollouts.json`, `policies.json`, the
//!   learning curve (SVG and PNG).
//!
//! Depends on `bus` (wire contract), `learner` (the experiment schema) and
//! `sim-valve` (the valve's configuration and success criterion).

pub mod children;
pub mod inprocess;
pub mod resolve;
pub mod results;
pub mod run;

pub use resolve::{find_experiment, resolve, Overrides, PlantConfig, ResolveError, Resolved};
pub use run::{run, LabError, RunOptions, RunReport};
