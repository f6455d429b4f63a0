//! `lab`, the user's entry point: runs an experiment's processes over Zenoh
//! and writes its results.
//!
//! * [`resolve`]: experiment file + command-line overrides → the resolved
//!   experiment, with the plant's settings resolved by the plant.
//! * [`plant`]: asking a plant's program (`resolve`, `plot`).
//! * [`children`]: child processes in their own process groups, stderr
//!   captured, stopped in order, never orphaned: each gets `lab`'s pid
//!   (`bus::cli::PARENT_PID_ENV`) and stops as on SIGTERM when `lab` dies,
//!   however it dies.
//! * [`run`]: `lab run` from start to finish (embedded router, liveliness,
//!   progress, results).
//! * [`keys`]: `lab keys`, a development CA and per-node certificates for
//!   secure mode.
//! * [`results`]: `summary.json`, `rollouts.json`, `policies.json`,
//!   `predictions.json`, the learning curve, predicted `J` against real
//!   cost and the predicted trajectories (SVG and PNG). A recorded run's
//!   results are rebuilt from its `log.mcap` ([`run::rebuild_from_log`]),
//!   at the end of `lab run` and by `lab report`, identically.
//! * [`study`]: what a study of prior means over seeds computes from its
//!   runs: box-plot statistics and the paired Wilcoxon signed-rank test,
//!   the figures (SVG and PNG) and `report.md`; `lab report`
//!   ([`study::rebuild`]) rebuilds a run's or a study's results from the
//!   logs alone.
//!
//! Depends on `bus` (wire contract), `learner` (the experiment schema) and
//! `plant-spec` (the sections a plant reads, the success criterion, the
//! plant binary's contract). It depends on no plant.
//!
//! # Plants
//!
//! A plant is a program plus an opaque table of settings. `[plant]` names
//! the program (`binary = "sim-valve"`: a bare name is looked for next to
//! `lab`, then on `PATH`; a name with a `/` is a path); every other key of
//! `[plant]` is the plant's own and `lab` never reads it. Before starting
//! anything, `lab run` asks the program to check and complete its settings
//! against the experiment (`<binary> resolve --experiment <file>`, see
//! [`plant_spec::contract`]); a refusal is shown as the plant worded it
//! (naming the field) and nothing starts. The resolved table goes to the
//! run's `config.toml` under `[plant]` and to its `plant.toml`, which the
//! program gets as `--config` when `lab` starts it (with the Zenoh flags
//! `--run`, `--mode client`, `--connect`, `--node <file name>` (or the
//! name of `lab run --plant-node`) and, if
//! asked, `--realtime` and `--format json` for `lab run --format json`). If the resolution says `plots = true`, `lab` runs
//! `<binary> plot` after every episode, into `<run dir>/paths/`. Success is
//! the experiment's declared `[task.success]` (which state entries,
//! target, window, measure, threshold, unit and scale:
//! [`plant_spec::SuccessSpec`]), scored by `lab` the same way for every
//! plant.
//!
//! ## Adding a plant
//!
//! A contributor touches only:
//!
//! 1. **The plant's own crate or program**, e.g. `sim-pendulum/` (added to
//!    the workspace's `members` if it is a Rust crate) or a Python bridge
//!    installed on `PATH`. It serves the plant on the bus (for Rust, the
//!    `bus::Plant` trait and `bus::PlantNode`, as `sim-valve/src/main.rs`;
//!    any language with `eclipse-zenoh` and the JSON encoding otherwise),
//!    reads `--config <plant.toml>`, and answers `resolve` (for Rust,
//!    `plant_spec::resolve_file` with the crate's own resolve function, as
//!    `sim_valve::resolve`) and, optionally, `plot`.
//! 2. **An experiment file**, `experiments/<name>.toml`, with
//!    `[plant] binary = "<program>"` and the plant's settings, and
//!    `[task.success]` declaring its criterion.
//!
//! Nothing in `lab` changes. To run the new plant in-process too
//! (`lab/examples/offline_run.rs`, a tuning tool), add one row to that
//! example's table of plants.

pub mod children;
pub mod inprocess;
pub mod keys;
pub mod plant;
pub mod resolve;
pub mod results;
pub mod run;
pub mod study;

pub use plant::PlantBinaries;
pub use resolve::{
    find_experiment, resolve, Overrides, PassThrough, PlantResolver, ResolveError, Resolved,
    ResolvedPlant,
};
pub use run::{run, LabError, RunOptions, RunReport, StallLimits};
