//! End-to-end tests that spawn the real PILCO Lab binaries live in `tests/`
//! of this crate once the binaries exist.
