//! Records all bus traffic to MCAP; replays, recovers and exports logs.
//!
//! Not built yet: see the open issues. This crate exists so the workspace
//! layout of the design is in place from the start.
