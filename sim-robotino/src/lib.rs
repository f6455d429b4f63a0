//! Festo Robotino XT simulator: omni base and a two-segment pneumatic continuum arm.
//!
//! Not built yet: see the open issues. This crate exists so the workspace
//! layout of the design is in place from the start.
