//! The user's entry point: starts an experiment's processes and writes its results.
//!
//! Not built yet: see the open issues. This crate exists so the workspace
//! layout of the design is in place from the start.
