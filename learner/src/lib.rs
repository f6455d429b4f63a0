//! The learner: collects rollouts, trains the GP dynamics model, optimises
//! the policy on it and publishes the parameters.
//!
//! * [`experiment`]: the experiment file (TOML) and its validation; seeds.
//! * [`dataset`]: the transitions `(x, u) → x'`.
//! * [`improve`]: one learning iteration, pure maths over `pilco`
//!   (GP training, policy search), seeded and deterministic.
//! * [`node`]: the protocol on the bus (episode requests, rollouts, policy
//!   publication and queryable, status).
//! * [`protocol`]: the episode protocol, transport-free (which episode
//!   comes next, which rollout answers which request, what a failed
//!   iteration does, each policy message); every driver below uses it.
//! * [`offline`]: a recorded run read back from its MCAP log, re-learned
//!   without a plant, or preloaded to resume it or start from it.
//!
//! Depends on `pilco` (maths), `bus` (wire contract) and `runlog` (reading
//! logs, in [`offline`]); the maths modules use neither Zenoh nor tokio.

pub mod dataset;
pub mod experiment;
pub mod improve;
pub mod node;
pub mod offline;
pub mod protocol;

pub use dataset::Dataset;
pub use experiment::{derive_seed, Experiment, ExperimentError, MeanChoice, SeedUse};
pub use improve::{improve, Improvement, LearnConfig, Progress};
pub use node::{EpisodeRecord, LearnerError, LearnerNode, NodeConfig, Outcome};
pub use policy_wire::Controller;
pub use protocol::{Prepared, Protocol, Schedule};
