//! Evaluates the current policy on each plant state and publishes actions.
//!
//! Not built yet: see the open issues. This crate exists so the workspace
//! layout of the design is in place from the start.
