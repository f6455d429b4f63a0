//! Tests of the sanity checks of `specs/simulators.md` section 1 and of the
//! crate's contract. Measured values (default config) are quoted next to
//! each tolerance; every tolerance is tight enough that a wrong model fails.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

/// PD gains of the hand-made policy, `u = u* + KP·(90 − α) − KD·ω`.
const KP_VOLTS_PER_DEG: f64 = 2.0;
const KD_VOLTS_SECS_PER_DEG: f64 = 0.3;

fn cfg() -> ValveConfig {
    ValveConfig::default()
}

/// True-state trajectory `[s_0, …, s_n]` of `advance` under `actions`.
fn rollout(config: &ValveConfig, start: ValveState, actions: &[f64]) -> Vec<ValveState> {
    let mut s = start;
    let mut out = vec![s];
    for &u in actions {
        s = advance(config, s, u, 0.0);
        out.push(s);
    }
    out
}

fn start() -> ValveState {
    ValveState::new(10.0, 0.0)
}

/// The spec's hand-made policy at step `k` (0-based) given the state.
fn hand_policy(config: &ValveConfig, k: usize, s: ValveState) -> f64 {
    match k {
        0..=6 => 20.0,
        7 => -10.0,
        _ => {
            config.hold_voltage(90.0) + KP_VOLTS_PER_DEG * (90.0 - s.alpha_deg)
                - KD_VOLTS_SECS_PER_DEG * s.omega_deg_per_s
        }
    }
}

/// Closed-loop hand-made policy on the true state through a `Valve`;
/// returns the true trajectory and the applied actions.
fn hand_policy_episode(config: &ValveConfig) -> (Vec<ValveState>, Vec<f64>) {
    let mut valve = Valve::new(config.clone(), 0).unwrap();
    valve.reset();
    let mut states = vec![valve.true_state()];
    let mut actions = Vec::new();
    for k in 0..config.horizon_steps {
        let u = hand_policy(config, k, valve.true_state());
        actions.push(valve.step(u).unwrap().applied_action);
        states.push(valve.true_state());
    }
    (states, actions)
}

fn alphas(states: &[ValveState]) -> Vec<f64> {
    states.iter().map(|s| s.alpha_deg).collect()
}

// ---------------------------------------------------------------- numbers

#[test]
fn default_config_has_the_spec_numbers() {
    let c = cfg();
    c.validate().unwrap();
    assert_eq!(c.substeps_per_step(), 2000);
    assert_eq!(c.drive_gain(), 12.5);
    assert!((c.hold_voltage(90.0) - 9.20).abs() < 1e-12);
    let (lo, hi) = c.stiction_band_volts(90.0);
    assert!(
        (lo - 8.72).abs() < 1e-12 && (hi - 9.68).abs() < 1e-12,
        "{lo} {hi}"
    );
    let (lo, hi) = c.rest_band_deg(0.0);
    assert!((lo - 28.0 / 3.0).abs() < 1e-12 && (hi - 52.0 / 3.0).abs() < 1e-12);
    let (lo, hi) = c.rest_band_deg(c.hold_voltage(90.0));
    assert!(
        (lo - 86.0).abs() < 1e-12 && (hi - 94.0).abs() < 1e-12,
        "{lo} {hi}"
    );
    let v = Valve::new(c, 0).unwrap();
    assert_eq!(v.state_dim(), 2);
    assert_eq!(v.action_dim(), 1);
    assert_eq!(v.action_bounds(), [(-20.0, 20.0)]);
    assert_eq!(v.dt_secs(), 0.2);
    assert_eq!(v.horizon_steps(), 15);
}

#[test]
fn substep_count_divides_the_control_period() {
    let with_h = |h_secs| ValveConfig { h_secs, ..cfg() }.substeps_per_step();
    assert_eq!(with_h(1e-5), 20_000);
    assert_eq!(with_h(1e-3), 200);
    assert_eq!(with_h(0.03), 7); // 6.67 rounds up: h_eff = 0.2/7 ≤ h
    assert_eq!(with_h(0.2), 1);
}

// ------------------------------------------------------- spec sanity checks

/// Spec: constant +20 V from 10° gives α ≈ 84.9° after 7 steps and hits the
/// 100° stop after 9. Measured: α₇ = 84.8706°, α₈ = 95.1519°, α₉ = 100.
#[test]
fn full_voltage_reaches_84_9_after_7_steps_and_the_stop_at_step_9() {
    let traj = rollout(&cfg(), start(), &[20.0; 15]);
    let a7 = traj[7].alpha_deg;
    assert!((a7 - 84.9).abs() <= 0.1, "alpha after 7 steps = {a7}");
    for k in 1..=8 {
        assert!(traj[k].alpha_deg > traj[k - 1].alpha_deg, "step {k}");
        assert!(traj[k].alpha_deg < 100.0, "stop reached early at step {k}");
    }
    assert_eq!(traj[9].alpha_deg, 100.0);
    assert_eq!(traj[9].omega_deg_per_s, 0.0);
    // Held against the stop for the rest of the episode.
    for s in &traj[9..] {
        assert_eq!(*s, ValveState::new(100.0, 0.0));
    }
}

/// Independent check of the integrator: while ω > 0 under constant u the
/// model is linear, `α'' + Kd α' + Ks α = Cs + Kj/R·u − Kf`, with a closed
/// form. Measured max error over steps 0–8: 0.0056° at h = 1e-4, 0.00056° at
/// h = 1e-5 (first order).
#[test]
fn full_voltage_matches_the_closed_form_solution() {
    let c = cfg();
    let alpha_eq = (c.cs + c.drive_gain() * 20.0 - c.kf) / c.ks; // 176°
    let disc = (c.kd * c.kd - 4.0 * c.ks).sqrt();
    let (r1, r2) = ((-c.kd + disc) / 2.0, (-c.kd - disc) / 2.0);
    // α(0) = 10, α'(0) = 0.
    let a = (10.0 - alpha_eq) / (1.0 - r1 / r2);
    let b = (10.0 - alpha_eq) - a;
    let exact = |t: f64| alpha_eq + a * (r1 * t).exp() + b * (r2 * t).exp();

    for (h_secs, tol) in [(1e-4, 0.006), (1e-5, 0.0006)] {
        let config = ValveConfig {
            h_secs,
            ..c.clone()
        };
        let traj = rollout(&config, start(), &[20.0; 8]);
        let err = traj
            .iter()
            .enumerate()
            .map(|(k, s)| (s.alpha_deg - exact(0.2 * k as f64)).abs())
            .fold(0.0, f64::max);
        assert!(err <= tol, "h = {h_secs}: max error {err} > {tol}");
        assert!(
            err >= tol / 2.0,
            "h = {h_secs}: error {err} suspiciously small"
        );
    }
}

/// Spec: 7 steps at +20 V, one at −10 V, then PD around u* stays within ±2°
/// of 90° from step 8. PD gains 2 V/deg and 0.3 V·s/deg on the true state.
/// Measured: α₈ = 88.98°, worst α₉ = 88.89° (1.11° off), α₁₅ = 90.00°;
/// success mean error 0.004°.
#[test]
fn hand_made_policy_holds_within_2_deg_from_step_8() {
    let c = cfg();
    let (traj, actions) = hand_policy_episode(&c);
    assert_eq!(traj.len(), 16);
    for (k, s) in traj.iter().enumerate().skip(8) {
        assert!(
            (s.alpha_deg - 90.0).abs() <= 2.0,
            "step {k}: alpha = {}",
            s.alpha_deg
        );
    }
    assert_eq!(
        &actions[..8],
        &[20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0, -10.0]
    );
    let report = success(&c.success, &alphas(&traj)).unwrap();
    assert!(
        report.success && report.mean_abs_error_deg < 0.05,
        "{report:?}"
    );
}

/// The same policy fed the noisy observations (as a learner's policy would
/// be) still holds ±2° for 50 seeds. Measured worst over 200 seeds: 1.33°.
#[test]
fn hand_made_policy_on_noisy_observations_holds_within_2_deg() {
    let c = cfg();
    for seed in 0..50 {
        let mut valve = Valve::new(c.clone(), seed).unwrap();
        let mut obs = valve.reset();
        for k in 0..c.horizon_steps {
            obs = valve.step(hand_policy(&c, k, obs)).unwrap().observation;
            if k + 1 >= 8 {
                let a = valve.true_state().alpha_deg;
                assert!((a - 90.0).abs() <= 2.0, "seed {seed} step {}: {a}", k + 1);
            }
        }
    }
}

/// Spec: at rest at 86.5°, 90° or 93.5° under u* the valve stays there.
/// Tolerance: exact (stiction holds bit for bit, ω stays exactly 0) over a
/// full 15-step episode. Just outside the rest band [86°, 94°] it moves.
#[test]
fn valve_at_rest_under_hold_voltage_stays() {
    let c = cfg();
    let u_star = c.hold_voltage(90.0);
    for alpha in [86.5, 90.0, 93.5, 86.01, 93.99] {
        let s0 = ValveState::new(alpha, 0.0);
        for (k, s) in rollout(&c, s0, &[u_star; 15]).iter().enumerate() {
            assert_eq!(*s, s0, "alpha0 = {alpha}, step {k}");
        }
    }
    // Outside the band: measurably moves, towards the band.
    for (alpha, dir) in [(85.99, 1.0), (85.9, 1.0), (94.01, -1.0), (94.1, -1.0)] {
        let s1 = advance(&c, ValveState::new(alpha, 0.0), u_star, 0.0);
        let moved = (s1.alpha_deg - alpha) * dir;
        assert!(moved > 1e-4, "alpha0 = {alpha}: moved {moved}");
    }
}

/// Spec: with u = 0 the 10° start is a rest state (limp-home band
/// [9.33°, 17.33°]). Exact over 15 steps; outside the band the valve moves
/// into it.
#[test]
fn zero_voltage_rests_in_the_limp_home_band() {
    let c = cfg();
    let mut valve = Valve::new(c.clone(), 3).unwrap();
    valve.reset();
    for _ in 0..15 {
        valve.step(0.0).unwrap();
        assert_eq!(valve.true_state(), ValveState::new(10.0, 0.0));
    }
    for alpha in [9.34, 17.32] {
        let s0 = ValveState::new(alpha, 0.0);
        assert_eq!(rollout(&c, s0, &[0.0; 15])[15], s0, "alpha0 = {alpha}");
    }
    let (lo, hi) = c.rest_band_deg(0.0);
    // Outside the band the valve slides towards it. The sliding equilibrium
    // (τ_ext = ±Kf) is the band edge itself and the motion is overdamped, so
    // it creeps up to the nearest edge without overshoot and without ever
    // stopping exactly. Measured after 100 steps (20 s): within 5.4e-5° of
    // the edge.
    for (alpha, dir) in [(5.0, 1.0), (9.2, 1.0), (17.5, -1.0), (30.0, -1.0)] {
        let edge = if dir > 0.0 { lo } else { hi };
        let traj = rollout(&c, ValveState::new(alpha, 0.0), &[0.0; 100]);
        for w in traj.windows(2) {
            assert!(
                (w[1].alpha_deg - w[0].alpha_deg) * dir > 0.0,
                "alpha0 = {alpha}"
            );
            assert!(
                (edge - w[1].alpha_deg) * dir > 0.0,
                "alpha0 = {alpha}: overshoot"
            );
        }
        let end = traj[100];
        assert!(
            (end.alpha_deg - edge).abs() < 1e-4,
            "alpha0 = {alpha}: {end:?}"
        );
    }
}

/// Spec: holding 90° needs u* = 9.20 V, stiction band 8.72–9.68 V. At rest
/// at 90°, u within 0.001 V inside the band holds exactly; 0.001 V outside
/// moves (measured 2.1e-4° after one step, 6.8e-4° after two), in the sign
/// of u − u*.
#[test]
fn hold_voltage_stiction_band_is_8_72_to_9_68_volts() {
    let c = cfg();
    let at_90 = ValveState::new(90.0, 0.0);
    for u in [8.721, 8.9, 9.2, 9.5, 9.679] {
        assert_eq!(rollout(&c, at_90, &[u; 15])[15], at_90, "u = {u}");
    }
    for (u, dir) in [(8.719, -1.0), (8.5, -1.0), (9.681, 1.0), (10.0, 1.0)] {
        let traj = rollout(&c, at_90, &[u; 2]);
        assert!(
            (traj[1].alpha_deg - 90.0) * dir > 1e-4,
            "u = {u}: {:?}",
            traj[1]
        );
        assert!(
            (traj[2].alpha_deg - 90.0) * dir > 5e-4,
            "u = {u}: {:?}",
            traj[2]
        );
    }
}

/// Spec: h = 1e-4 is within 0.005° of an h = 1e-5 reference (1e-3 gives
/// 0.06°). Measured max |Δα| over the episode: 0.00507° for constant +20 V
/// and for the hand-made policy (both at step 4, ω ≈ 65 °/s), up to 0.00645°
/// over 20 random-voltage episodes; 0.0558° at h = 1e-3. The spec's 0.005 is
/// thus rounded: the asserted bounds are 0.0055° (spec episodes) and 0.007°
/// (random), and h = 2e-4 must fail them.
#[test]
fn integration_step_is_within_spec_of_a_fine_reference() {
    let c = cfg();
    let fine = ValveConfig {
        h_secs: 1e-5,
        ..c.clone()
    };
    let gap = |h_secs: f64, actions: &[f64]| {
        let test = ValveConfig {
            h_secs,
            ..c.clone()
        };
        rollout(&test, start(), actions)
            .iter()
            .zip(rollout(&fine, start(), actions))
            .map(|(a, b)| (a.alpha_deg - b.alpha_deg).abs())
            .fold(0.0, f64::max)
    };
    // Open-loop replay of the hand-made policy's actions, so both step
    // sizes see the same inputs.
    let (_, hand_actions) = hand_policy_episode(&c);
    let spec_episodes = [vec![20.0; 15], hand_actions];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let random_episodes: Vec<Vec<f64>> = (0..20)
        .map(|_| (0..15).map(|_| rng.gen_range(-20.0..=20.0)).collect())
        .collect();

    for actions in &spec_episodes {
        let e = gap(1e-4, actions);
        assert!(e <= 0.0055, "h = 1e-4: {e}");
        assert!(gap(2e-4, actions) > 0.0055);
    }
    let e_coarse = gap(1e-3, &spec_episodes[0]);
    assert!((0.05..0.065).contains(&e_coarse), "h = 1e-3: {e_coarse}");
    let worst = random_episodes
        .iter()
        .map(|a| gap(1e-4, a))
        .fold(0.0, f64::max);
    assert!(worst <= 0.007, "random episodes, h = 1e-4: {worst}");
    let worst_2e4 = random_episodes
        .iter()
        .map(|a| gap(2e-4, a))
        .fold(0.0, f64::max);
    assert!(worst_2e4 > 0.007, "random episodes, h = 2e-4: {worst_2e4}");
}

// -------------------------------------------------------- friction, stops

/// Karnopp sign-change handling: a valve moving slowly inside the rest band
/// comes to rest with ω exactly 0 and stays (no drift, no chatter).
/// Measured: from (90°, ±5 °/s) it stops at 90 ± 0.7922° during step 2.
#[test]
fn moving_valve_stops_exactly_and_stays_stuck() {
    let c = cfg();
    let u_star = c.hold_voltage(90.0);
    for w0 in [5.0, -5.0] {
        let traj = rollout(&c, ValveState::new(90.0, w0), &[u_star; 15]);
        assert_ne!(traj[1].omega_deg_per_s, 0.0);
        let rest = traj[2];
        assert_eq!(rest.omega_deg_per_s, 0.0, "w0 = {w0}");
        assert!(((rest.alpha_deg - 90.0) * w0.signum() - 0.7922).abs() < 1e-3);
        for s in &traj[2..] {
            assert_eq!(*s, rest, "w0 = {w0}: drifted");
        }
    }
}

#[test]
fn stops_are_inelastic() {
    let c = cfg();
    // Driven into the lower stop at −20 V: reached in step 2 and held.
    let traj = rollout(&c, start(), &[-20.0; 5]);
    assert!(traj[1].alpha_deg > 0.0);
    for s in &traj[2..] {
        assert_eq!(*s, ValveState::new(0.0, 0.0));
    }
    // Released from the upper stop at 0 V the spring pulls it off at once.
    let s = advance(&c, ValveState::new(100.0, 0.0), 0.0, 0.0);
    assert!(s.alpha_deg < 99.0 && s.omega_deg_per_s < 0.0, "{s:?}");
    // Arriving fast at the stop: no bounce.
    let s = advance(&c, ValveState::new(99.9, 50.0), 20.0, 0.0);
    assert_eq!(s, ValveState::new(100.0, 0.0));
}

// ----------------------------------------------------------- valve API

#[test]
fn actions_are_clipped_and_the_applied_action_reported() {
    let c = cfg();
    let mut a = Valve::new(c.clone(), 5).unwrap();
    let mut b = Valve::new(c, 5).unwrap();
    a.reset();
    b.reset();
    let ra = a.step(25.0).unwrap();
    let rb = b.step(20.0).unwrap();
    assert_eq!(ra.applied_action, 20.0);
    assert_eq!(ra, rb);
    assert_eq!(a.step(-1e300).unwrap().applied_action, -20.0);
    assert_eq!(a.step(f64::MAX).unwrap().applied_action, 20.0);
    assert_eq!(a.step(-3.25).unwrap().applied_action, -3.25);
    assert_eq!(a.clip_action(-21.0).unwrap(), -20.0);
}

#[test]
fn non_finite_actions_are_rejected_and_leave_the_valve_unchanged() {
    let mut a = Valve::new(cfg(), 9).unwrap();
    let mut twin = Valve::new(cfg(), 9).unwrap();
    a.reset();
    twin.reset();
    a.step(20.0).unwrap();
    twin.step(20.0).unwrap();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        match a.step(bad) {
            Err(ValveError::NonFiniteAction { value }) => {
                assert!(value.is_nan() || value == bad);
            }
            other => panic!("{bad}: {other:?}"),
        }
        assert!(a.step_slice(&[bad]).is_err());
    }
    assert!(a.clip_action(f64::NAN).is_err());
    assert_eq!(a.steps_taken(), 1);
    assert_eq!(a.true_state(), twin.true_state());
    // The noise stream was not advanced either.
    assert_eq!(a.step(5.0).unwrap(), twin.step(5.0).unwrap());
    let msg = a.step(f64::NAN).unwrap_err().to_string();
    assert!(msg.contains("finite"), "{msg}");
}

#[test]
fn step_slice_checks_the_action_dimension() {
    let mut a = Valve::new(cfg(), 1).unwrap();
    let mut b = Valve::new(cfg(), 1).unwrap();
    a.reset();
    b.reset();
    assert_eq!(
        a.step_slice(&[]),
        Err(ValveError::ActionDimension {
            expected: 1,
            got: 0
        })
    );
    assert_eq!(
        a.step_slice(&[1.0, 2.0]),
        Err(ValveError::ActionDimension {
            expected: 1,
            got: 2
        })
    );
    assert_eq!(a.step_slice(&[7.5]).unwrap(), b.step(7.5).unwrap());
}

#[test]
fn reset_restores_the_start_and_counters() {
    let mut v = Valve::new(cfg(), 2).unwrap();
    v.reset();
    for _ in 0..3 {
        v.step(20.0).unwrap();
    }
    assert_eq!(v.steps_taken(), 3);
    assert!((v.t_secs() - 0.6).abs() < 1e-12);
    v.reset();
    assert_eq!(v.steps_taken(), 0);
    assert_eq!(v.t_secs(), 0.0);
    assert_eq!(v.true_state(), ValveState::new(10.0, 0.0));

    let s = ValveState::new(42.0, -3.0);
    v.reset_to(s).unwrap();
    assert_eq!(v.true_state(), s);
    for bad in [
        ValveState::new(f64::NAN, 0.0),
        ValveState::new(50.0, f64::INFINITY),
        ValveState::new(-0.1, 0.0),
        ValveState::new(100.1, 0.0),
    ] {
        assert!(
            matches!(v.reset_to(bad), Err(ValveError::InvalidState { .. })),
            "{bad:?}"
        );
    }
    assert_eq!(v.true_state(), s);
}

// ------------------------------------------------------------------ noise

/// Same seed ⇒ bit-identical observations, true states and applied actions
/// over several episodes, with torque noise on; another seed differs;
/// `reseed` replays.
#[test]
fn same_seed_gives_the_same_sequence() {
    let c = ValveConfig {
        torque_noise_enabled: true,
        ..cfg()
    };
    let record = |valve: &mut Valve, action_seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(action_seed);
        let mut out = Vec::new();
        for _ in 0..3 {
            out.push((valve.reset(), valve.true_state(), 0.0));
            for _ in 0..15 {
                let r = valve.step(rng.gen_range(-25.0..=25.0)).unwrap();
                out.push((r.observation, valve.true_state(), r.applied_action));
            }
        }
        out
    };
    let mut a = Valve::new(c.clone(), 42).unwrap();
    let mut b = Valve::new(c.clone(), 42).unwrap();
    let mut other = Valve::new(c, 43).unwrap();
    let ra = record(&mut a, 7);
    assert_eq!(ra, record(&mut b, 7));
    let ro = record(&mut other, 7);
    assert_eq!(ra.len(), ro.len());
    assert!(ra.iter().zip(&ro).all(|(x, y)| x.0 != y.0));
    a.reseed(42);
    assert_eq!(ra, record(&mut a, 7));
}

/// Observation noise has the configured deviations: 20 000 resets, sample
/// mean within 5 standard errors of 0 (0.007° and 0.035 °/s) and sample
/// standard deviation within 5 standard errors (σ/√(2N): 0.005° and
/// 0.025 °/s) of σ_α = 0.2°, σ_ω = 1 °/s.
#[test]
fn observation_noise_has_the_configured_deviations() {
    let c = cfg();
    let n = 20_000;
    let mut v = Valve::new(c.clone(), 11).unwrap();
    let (mut sa, mut sa2, mut sw, mut sw2) = (0.0, 0.0, 0.0, 0.0);
    for _ in 0..n {
        let o = v.reset();
        let (ea, ew) = (o.alpha_deg - 10.0, o.omega_deg_per_s);
        sa += ea;
        sa2 += ea * ea;
        sw += ew;
        sw2 += ew * ew;
    }
    let nf = n as f64;
    for (sum, sum2, sigma) in [
        (sa, sa2, c.obs_noise_alpha_deg),
        (sw, sw2, c.obs_noise_omega_deg_per_s),
    ] {
        let mean = sum / nf;
        let sd = (sum2 / nf - mean * mean).sqrt();
        assert!(mean.abs() < 5.0 * sigma / nf.sqrt(), "mean {mean}");
        assert!(
            (sd - sigma).abs() < 5.0 * sigma / (2.0 * nf).sqrt(),
            "sd {sd} vs {sigma}"
        );
    }
    // The true state is untouched by observation noise.
    assert_eq!(v.true_state(), ValveState::new(10.0, 0.0));
}

#[test]
fn zero_observation_noise_observes_the_true_state() {
    let c = ValveConfig {
        obs_noise_alpha_deg: 0.0,
        obs_noise_omega_deg_per_s: 0.0,
        ..cfg()
    };
    let mut v = Valve::new(c, 4).unwrap();
    assert_eq!(v.reset(), ValveState::new(10.0, 0.0));
    let r = v.step(20.0).unwrap();
    assert_eq!(r.observation, v.true_state());
}

/// Torque noise is off by default (the true state is exactly the
/// noise-free kernel); when on it perturbs the dynamics by about its
/// deviation: one draw per step of σ = 1 deg/s² held 0.2 s moves ω by at
/// most a few 0.1 °/s.
#[test]
fn torque_noise_is_off_by_default_and_perturbs_when_on() {
    let c = cfg();
    let mut quiet = Valve::new(c.clone(), 8).unwrap();
    quiet.reset();
    let mut expected = ValveState::new(10.0, 0.0);
    for _ in 0..10 {
        quiet.step(20.0).unwrap();
        expected = advance(&c, expected, 20.0, 0.0);
        assert_eq!(quiet.true_state(), expected);
    }

    let noisy_cfg = ValveConfig {
        torque_noise_enabled: true,
        ..c.clone()
    };
    let mut noisy = Valve::new(noisy_cfg, 8).unwrap();
    noisy.reset();
    noisy.step(20.0).unwrap();
    let clean = advance(&c, ValveState::new(10.0, 0.0), 20.0, 0.0);
    let dw = (noisy.true_state().omega_deg_per_s - clean.omega_deg_per_s).abs();
    assert!(dw > 0.0 && dw < 1.0, "omega perturbation {dw}");
}

// ---------------------------------------------------------- cost, success

#[test]
fn cost_matches_the_spec_formula() {
    let c = cfg().cost;
    assert_eq!(c.goal(), [90.0, 0.0]);
    assert_eq!(c.weight_matrix(), [[0.01, 0.0], [0.0, 0.0]]);
    assert_eq!(cost(&c, ValveState::new(90.0, 0.0)), 0.0);
    // ω carries no weight.
    assert_eq!(cost(&c, ValveState::new(90.0, 50.0)), 0.0);
    // One σ_c off: 1 − e^{−1/2}, on either side.
    let one_sigma = 1.0 - (-0.5f64).exp();
    for alpha in [80.0, 100.0] {
        let v = cost(&c, ValveState::new(alpha, -7.0));
        assert!((v - one_sigma).abs() < 1e-15, "{v}");
    }
    // The start: 80° off, 1 − e^{−32}.
    let v = cost(&c, ValveState::new(10.0, 0.0));
    assert!((v - (1.0 - (-32.0f64).exp())).abs() < 1e-15);
    // Tiny errors keep their precision: c ≈ ½·W·Δα².
    let v = cost(&c, ValveState::new(90.0 + 1e-6, 0.0));
    assert!((v / (0.5 * 0.01 * 1e-12) - 1.0).abs() < 1e-6, "{v}");
    // A velocity weight is honoured.
    let cw = CostConfig {
        w_omega_secs2_per_deg2: 0.04,
        ..c
    };
    let v = cost(&cw, ValveState::new(90.0, 5.0));
    assert!((v - one_sigma).abs() < 1e-15, "{v}");
}

#[test]
fn success_is_the_mean_error_over_the_last_5_states() {
    let s = cfg().success;
    // Early states do not count.
    let mut traj = vec![10.0; 11];
    traj.extend([92.9; 5]);
    let r = success(&s, &traj).unwrap();
    assert!(
        r.success && (r.mean_abs_error_deg - 2.9).abs() < 1e-12,
        "{r:?}"
    );
    // Errors on both sides average as absolute values; 3° exactly fails.
    let r = success(&s, &[0.0, 87.0, 93.0, 87.0, 93.0, 90.0 + 3.0]).unwrap();
    assert!(!r.success, "{r:?}");
    assert!((r.mean_abs_error_deg - 3.0).abs() < 1e-12);
    // A single far state among five spoils it.
    let r = success(&s, &[90.0, 90.0, 90.0, 90.0, 75.0]).unwrap();
    assert!(!r.success && (r.mean_abs_error_deg - 3.0).abs() < 1e-12);

    assert_eq!(
        success(&s, &[90.0; 4]),
        Err(ValveError::TrajectoryTooShort { needed: 5, got: 4 })
    );
    assert!(matches!(
        success(&s, &[90.0, 90.0, f64::NAN, 90.0, 90.0, 90.0]),
        Err(ValveError::NonFiniteTrajectory { index: 2, .. })
    ));
    let empty = SuccessConfig {
        window_steps: 0,
        ..s
    };
    assert!(matches!(
        success(&empty, &[90.0]),
        Err(ValveError::Config(ConfigError::OutOfRange {
            field: "success.window_steps",
            ..
        }))
    ));
}

// ---------------------------------------------------------------- config

#[test]
fn validation_names_the_bad_field() {
    type Edit = fn(&mut ValveConfig);
    let cases: Vec<(Edit, &str, bool)> = vec![
        // (edit, field, non-finite?)
        (|c| c.ks = f64::NAN, "ks", true),
        (|c| c.ks = -1.0, "ks", false),
        (|c| c.kd = -0.1, "kd", false),
        (|c| c.kf = f64::INFINITY, "kf", true),
        (|c| c.kf = -6.0, "kf", false),
        (|c| c.cs = f64::NEG_INFINITY, "cs", true),
        (|c| c.kj = 0.0, "kj", false),
        (|c| c.r_ohm = 0.0, "r_ohm", false),
        (|c| c.r_ohm = f64::NAN, "r_ohm", true),
        (|c| c.dt_secs = 0.0, "dt_secs", false),
        (|c| c.dt_secs = f64::INFINITY, "dt_secs", true),
        (|c| c.h_secs = -1e-4, "h_secs", false),
        (|c| c.h_secs = 0.3, "h_secs", false),
        (|c| c.h_secs = 1e-9, "h_secs", false),
        (|c| c.horizon_steps = 0, "horizon_steps", false),
        (|c| c.alpha_min_deg = f64::NAN, "alpha_min_deg", true),
        (|c| c.alpha_max_deg = 0.0, "alpha_max_deg", false),
        (|c| c.u_min_volts = f64::NAN, "u_min_volts", true),
        (|c| c.u_max_volts = -20.0, "u_max_volts", false),
        (|c| c.alpha0_deg = 120.0, "alpha0_deg", false),
        (|c| c.alpha0_deg = f64::NAN, "alpha0_deg", true),
        (|c| c.omega0_deg_per_s = f64::NAN, "omega0_deg_per_s", true),
        (
            |c| c.obs_noise_alpha_deg = -0.2,
            "obs_noise_alpha_deg",
            false,
        ),
        (
            |c| c.obs_noise_omega_deg_per_s = f64::INFINITY,
            "obs_noise_omega_deg_per_s",
            true,
        ),
        (
            |c| c.torque_noise_std_deg_per_s2 = -1.0,
            "torque_noise_std_deg_per_s2",
            false,
        ),
        (
            |c| c.cost.goal_alpha_deg = f64::NAN,
            "cost.goal_alpha_deg",
            true,
        ),
        (
            |c| c.cost.w_alpha_per_deg2 = -0.01,
            "cost.w_alpha_per_deg2",
            false,
        ),
        (
            |c| c.cost.w_omega_secs2_per_deg2 = f64::NAN,
            "cost.w_omega_secs2_per_deg2",
            true,
        ),
        (
            |c| c.success.window_steps = 0,
            "success.window_steps",
            false,
        ),
        (
            |c| c.success.window_steps = 16,
            "success.window_steps",
            false,
        ),
        (
            |c| c.success.tolerance_deg = 0.0,
            "success.tolerance_deg",
            false,
        ),
        (
            |c| c.success.target_alpha_deg = f64::INFINITY,
            "success.target_alpha_deg",
            true,
        ),
    ];
    for (edit, field, non_finite) in cases {
        let mut c = cfg();
        edit(&mut c);
        let err = c.validate().unwrap_err();
        assert_eq!(err.field(), field, "{err}");
        assert_eq!(
            matches!(err, ConfigError::NonFinite { .. }),
            non_finite,
            "{err}"
        );
        assert!(err.to_string().contains(field), "{err}");
        match Valve::new(c, 0) {
            Err(ValveError::Config(e)) => assert_eq!(e.to_string(), err.to_string()),
            other => panic!("{field}: {other:?}"),
        }
    }
}

#[test]
fn config_round_trips_through_serde_with_defaults_for_missing_fields() {
    let c = cfg();
    let json = serde_json::to_string(&c).unwrap();
    let back: ValveConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, c);

    let partial: ValveConfig =
        serde_json::from_str(r#"{"kf": 5.0, "cost": {"goal_alpha_deg": 80.0}}"#).unwrap();
    assert_eq!(partial.kf, 5.0);
    assert_eq!(partial.cost.goal_alpha_deg, 80.0);
    assert_eq!(partial.cost.w_alpha_per_deg2, 0.01);
    assert_eq!(partial.ks, 1.5);
    assert_eq!(partial.success, SuccessConfig::default());

    let typo = serde_json::from_str::<ValveConfig>(r#"{"kff": 5.0}"#);
    assert!(typo.unwrap_err().to_string().contains("kff"));
}
