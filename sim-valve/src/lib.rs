//! Throttle-valve plant: the spring-loaded flap of the PILCO paper's Eq. 17,
//! as specified in `specs/simulators.md` section 1.
//!
//! # Units
//!
//! **Degrees and seconds**, everywhere: α in deg, ω in deg/s, the torque-like
//! terms in deg/s² (the model has unit inertia), the action in volts, times
//! in seconds. Only this reading of Eq. 17 is physical: with u = 0 the valve
//! rests anywhere in the limp-home band [(Cs − Kf)/Ks, (Cs + Kf)/Ks] =
//! [9.33°, 17.33°], so the 10° start is a rest state. (Read in radians, the
//! start would not be at rest and the free equilibrium would be 764°.)
//!
//! # Model
//!
//! State `s = (α, ω)`, action `u ∈ [−20, 20] V` clipped and held over a
//! control period Δt = 0.2 s:
//!
//! ```text
//! dα/dt = ω
//! dω/dt = τ_ext − Kd·ω − F_c
//! τ_ext = −Ks·α + Cs + (Kj/R)·u       Ks = 1.5, Kd = 3, Kf = 6, Cs = 20, Kj = 50, R = 4
//! ```
//!
//! Coulomb friction with stiction (Karnopp): while moving, `F_c = Kf·sgn ω`;
//! at rest the valve stays stuck while |τ_ext| ≤ Kf and breaks away with
//! `F_c = Kf·sgn τ_ext` otherwise; if ω would change sign inside a sub-step
//! it is set to 0 and stiction is re-tested at the next one. Integration is
//! semi-implicit Euler (ω first, then α with the new ω) with internal step
//! h = 1e−4 s, within 0.005° of an h = 1e−5 s reference. The stops at 0° and
//! 100° are inelastic: α is clamped and a velocity into the stop is zeroed.
//! See [`dynamics::advance`] for the exact sub-step.
//!
//! Useful numbers (default config): holding 90° needs u* = 9.20 V, and a
//! valve at rest at 90° stays there for u in the stiction band 8.72–9.68 V
//! ([`ValveConfig::hold_voltage`], [`ValveConfig::stiction_band_volts`]);
//! under u* it rests anywhere in [86°, 94°] ([`ValveConfig::rest_band_deg`]).
//! Full voltage from 10° gives α ≈ 84.9° after 7 steps and reaches the 100°
//! stop at the 9th.
//!
//! Observations add Gaussian noise σ_α = 0.2°, σ_ω = 1 °/s to the true
//! state; optional torque noise (off by default) perturbs the dynamics. All
//! noise comes from a ChaCha8 stream seeded at [`Valve::new`], so a seed
//! fixes the whole episode.
//!
//! The task ([`cost`], [`success`]): reach and hold α = 90°, cost
//! `1 − exp(−½ (s−g)ᵀ W (s−g))` with g = (90, 0), W = diag(1/10², 0);
//! success is a mean |α − 90°| below 3° over the last 5 states.
//!
//! Every constant is a field of [`ValveConfig`]; its `Default` is the
//! specification.
//!
//! # Dependencies
//!
//! The simulation itself ([`config`], [`dynamics`], [`valve`], [`cost`]) is
//! plain: no I/O, no Zenoh, no async. [`plant`] adapts a [`Valve`] to
//! `bus::Plant`, so the shared plant-node loop serves it over Zenoh; the
//! `sim-valve` binary (`src/main.rs`) is that loop with a command line.
//! [`resolve`] checks the valve's settings in an experiment against the
//! experiment (`sim-valve resolve`, the plant's side of `lab`'s contract,
//! see `plant_spec::contract`).
//!
//! ```
//! use sim_valve::{Valve, ValveConfig};
//!
//! let mut valve = Valve::new(ValveConfig::default(), 7)?;
//! let _start = valve.reset();
//! let out = valve.step(25.0)?; // clipped
//! assert_eq!(out.applied_action, 20.0);
//! assert!(valve.true_state().alpha_deg > 10.0);
//! # Ok::<(), sim_valve::ValveError>(())
//! ```

pub mod config;
pub mod cost;
pub mod dynamics;
pub mod error;
pub mod plant;
pub mod resolve;
pub mod valve;

pub use config::{CostConfig, SuccessConfig, ValveConfig, MAX_SUBSTEPS_PER_STEP};
pub use cost::{cost, success, SuccessReport};
pub use dynamics::{advance, ValveState};
pub use error::{ConfigError, ValveError};
pub use plant::{episode_seed, ValvePlant};
pub use resolve::{resolve, resolve_output};
pub use valve::{StepResult, Valve, ACTION_DIM, STATE_DIM};

#[cfg(test)]
mod spec_tests;
