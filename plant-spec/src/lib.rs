//! What a plant reads of an experiment, and the plant binary's contract
//! with `lab`. No Zenoh, no async (the only I/O is reading an experiment
//! file in [`contract::resolve_file`]): a plant crate, the learner and
//! `lab` all depend on it.
//!
//! * [`sections`]: the experiment sections a plant needs, defined once
//!   here and used by the learner's `Experiment` too: `[plant]`
//!   ([`PlantSection`]: the plant's binary and its own settings, opaque to
//!   everyone but the plant), `[protocol]`, `[task]` and `[cost]`, with
//!   their validation; [`PlantView`] is an experiment file as a plant sees
//!   it (the learner's sections are ignored).
//! * [`success`]: the declared success criterion `[task.success]` and its
//!   evaluation on a rollout's states ([`SuccessSpec::evaluate`]).
//! * [`contract`]: the subcommands a plant binary offers `lab`
//!   (`resolve`, optionally `plot`) and what they print.
//!
//! # Why a crate of its own
//!
//! The plants must read the experiment's protocol, task and cost to check
//! their own settings against them, and must not depend on the learner
//! (which owns the whole experiment and the mathematics). `bus` is the
//! wire contract and brings Zenoh and tokio; the success evaluation that
//! `lab` runs, and a plant's resolution, need neither. So the sections live
//! here, once, and `learner::Experiment` is built from them.

pub mod contract;
pub mod error;
pub mod sections;
pub mod success;

pub use contract::{resolve_file, PlotRollout, ResolveOutput, PLOT, RESOLVE};
pub use error::{FieldError, SpecError};
pub use sections::{
    check_vec, upgrade_logged_plant, validate_sections, CostSpec, CostWeights, EpisodeKind,
    PlantSection, PlantView, Protocol, Task,
};
pub use success::{Measure, SuccessOutcome, SuccessSpec};
