//! The contract every PILCO Lab process speaks: message types, key expressions, codec, Zenoh session setup and the plant-node loop.
//!
//! Not built yet: see the open issues. This crate exists so the workspace
//! layout of the design is in place from the start.
