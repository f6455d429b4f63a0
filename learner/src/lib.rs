//! Collects rollouts, trains the GP dynamics model, optimises the policy and publishes its parameters.
//!
//! Not built yet: see the open issues. This crate exists so the workspace
//! layout of the design is in place from the start.
