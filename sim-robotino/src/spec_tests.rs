//! Tests of the checks of `specs/simulators.md` section 2 and of the
//! crate's contract. Measured values (default config) are quoted next to
//! each tolerance; run with `--nocapture` to see them printed. Every
//! tolerance is tight enough that a wrong model fails.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::kinematics::world_from_base;

/// The default config with every noise source off.
fn noise_free() -> RobotinoConfig {
    let mut c = RobotinoConfig::default();
    c.base.slip_std = 0.0;
    c.pneumatics.pressure_noise_std_bar = 0.0;
    c.tracking = TrackingNoiseConfig {
        base_position_std_m: 0.0,
        base_heading_std_rad: 0.0,
        tcp_position_std_m: 0.0,
        tcp_angle_std_rad: 0.0,
    };
    c
}

fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn tcp_position(x: &[f64; STATE_DIM]) -> &[f64] {
    &x[state_index::X..=state_index::Z]
}

fn uniform_action(rng: &mut ChaCha8Rng, bounds: &[(f64, f64); ACTION_DIM]) -> [f64; ACTION_DIM] {
    bounds.map(|(lo, hi)| rng.gen_range(lo..=hi))
}

// ---------------------------------------------------------------------------
// Constant-curvature kinematics

#[test]
fn constant_curvature_forward_inverse_round_trip() {
    let arm = ArmConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut worst_lengths = 0.0_f64;
    let mut worst_arc = 0.0_f64;
    let mut worst_tip = 0.0_f64;
    for seg in &arm.segments {
        for _ in 0..2000 {
            // Lengths anywhere in the pressure range's [L0, 1.3 L0], and
            // sometimes all three almost equal (nearly straight).
            let lengths: [f64; 3] = if rng.gen_bool(0.1) {
                let l: f64 = rng.gen_range(1.0..1.3) * seg.rest_length_m;
                [l, l + rng.gen_range(-1e-9..1e-9), l]
            } else {
                std::array::from_fn(|_| rng.gen_range(1.0..1.3) * seg.rest_length_m)
            };
            // Lengths → arc → lengths.
            let arc = seg.arc_from_lengths(lengths).unwrap();
            let back = seg.lengths_from_arc(&arc).unwrap();
            worst_lengths = worst_lengths.max(dist(&lengths, &back));

            // Arc → lengths → arc (φ is defined only for a bent segment).
            let again = seg.arc_from_lengths(back).unwrap();
            worst_arc = worst_arc
                .max((again.arc_length_m - arc.arc_length_m).abs())
                .max((again.curvature_per_m - arc.curvature_per_m).abs() * seg.bellow_distance_m);
            if arc.bend_angle_rad() > 1e-3 {
                let dphi = wrap_angle(again.bending_plane_rad - arc.bending_plane_rad);
                worst_arc = worst_arc.max(dphi.abs() * seg.bellow_distance_m);
            }

            // Lengths → arc → tip position → arc → lengths (inverse from the
            // task space).
            let tip = arc.base_from_tip().translation.vector;
            let from_tip = ArcParams::from_tip_position([tip.x, tip.y, tip.z]).unwrap();
            let l_tip = seg.lengths_from_arc(&from_tip).unwrap();
            worst_tip = worst_tip.max(dist(&lengths, &l_tip));
        }
    }
    println!(
        "round trip, worst error: lengths {worst_lengths:.2e} m, arc {worst_arc:.2e} m, via tip {worst_tip:.2e} m"
    );
    // Measured: 1.0e-16 m, 9.3e-15 m, 5.5e-16 m.
    assert!(worst_lengths <= 1e-12, "{worst_lengths}");
    assert!(worst_arc <= 1e-12, "{worst_arc}");
    assert!(worst_tip <= 1e-12, "{worst_tip}");
}

#[test]
fn bellows_are_concentric_arcs_of_the_segment_transform() {
    // Independent geometry: bellow i runs from b_i = d (cos β_i, sin β_i, 0)
    // to T·b_i along a concentric circular arc of the same angle θ, so its
    // chord is `2 sin(θ/2) / θ · l_i`. This checks the transform and
    // `l_i = ℓ(1 − κ d cos(β_i − φ))` against each other.
    let seg = ArmConfig::default().segments[1].clone();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut worst = 0.0_f64;
    for _ in 0..1000 {
        let lengths: [f64; 3] = std::array::from_fn(|_| rng.gen_range(0.12..0.156));
        let arc = seg.arc_from_lengths(lengths).unwrap();
        let t = arc.base_from_tip();
        let theta = arc.bend_angle_rad();
        for (l, beta) in lengths.iter().zip(seg.bellow_angles_rad()) {
            let b = nalgebra::Point3::new(
                seg.bellow_distance_m * beta.cos(),
                seg.bellow_distance_m * beta.sin(),
                0.0,
            );
            let chord = (t * b - b).norm();
            let expected = if theta > 1e-8 {
                2.0 * (theta / 2.0).sin() / theta * l
            } else {
                *l
            };
            worst = worst.max((chord - expected).abs());
        }
        // The tip's z axis is the backbone tangent R_z(φ) R_y(θ) e_z.
        let z = t.rotation * nalgebra::Vector3::z();
        let (s, c) = arc.bending_plane_rad.sin_cos();
        let expected = nalgebra::Vector3::new(c * theta.sin(), s * theta.sin(), theta.cos());
        worst = worst.max((z - expected).norm());
    }
    println!("bellow chords vs segment transform, worst {worst:.2e}");
    assert!(worst < 1e-14, "{worst}");
}

#[test]
fn arm_length_is_0_36_m_at_0_bar_and_0_438_m_at_1_5_bar() {
    let c = RobotinoConfig::default();
    let reach = |p: f64| {
        let l = c.pneumatics.rest_lengths_m(&c.arm, &[p; 6]);
        c.arm.mount_from_tcp(&l).unwrap().translation.vector.norm()
    };
    let (at0, at15) = (reach(0.0), reach(1.5));
    println!("arm length: {at0:.6} m at 0 bar, {at15:.6} m at 1.5 bar");
    assert!((at0 - 0.36).abs() < 1e-12, "{at0}");
    assert!((at15 - 0.438).abs() < 1e-12, "{at15}");
}

#[test]
fn segments_bend_at_most_about_40_degrees_and_pitch_stays_clear_of_90() {
    // θ = κℓ = 2·sqrt(spread)/(3d) is largest with one bellow at one end of
    // [L0, 1.3 L0] and two at the other: θ_max = 0.2·L0/d.
    let c = RobotinoConfig::default();
    let mut max_bend = [0.0_f64; 2];
    let mut max_pitch = 0.0_f64;
    let levels = [0.0, 0.5, 1.0, 1.5];
    for code in 0..levels.len().pow(6) {
        let mut k = code;
        let p: [f64; 6] = std::array::from_fn(|_| {
            let v = levels[k % levels.len()];
            k /= levels.len();
            v
        });
        let l = c.pneumatics.rest_lengths_m(&c.arm, &p);
        let arcs = c.arm.arcs(&l).unwrap();
        for (m, arc) in max_bend.iter_mut().zip(&arcs) {
            *m = m.max(arc.bend_angle_rad());
        }
        let pose = c.arm.tcp_pose([0.0, 0.0, 0.0], &l).unwrap();
        max_pitch = max_pitch.max(pose[4].abs());
    }
    let expected = c
        .arm
        .segments
        .clone()
        .map(|s| 0.2 * s.rest_length_m / s.bellow_distance_m);
    println!(
        "max bend: segment 1 {:.2}°, segment 2 {:.2}°; max |pitch| {:.1}°",
        max_bend[0].to_degrees(),
        max_bend[1].to_degrees(),
        max_pitch.to_degrees()
    );
    // Measured: 40.11° and 40.44°; |pitch| ≤ 80.6°.
    for (m, e) in max_bend.iter().zip(expected) {
        assert!((m - e).abs() < 1e-12, "{m} vs {e}");
        assert!((38f64.to_radians()..42f64.to_radians()).contains(m));
    }
    assert!(max_pitch < 85f64.to_radians(), "{max_pitch}");
}

// ---------------------------------------------------------------------------
// Initial state, goals, cost

#[test]
fn s0_matches_the_spec() {
    let r = Robotino::new(RobotinoConfig::default(), 0).unwrap();
    let x0 = r.true_observation().unwrap();
    println!("s0 = {x0:?}");
    // Printed: s₀ = (0, 0, 0, 0.421, 0, 0.149, 0, 0, 0); measured
    // (…, 0.421399, 0, 0.148601, …).
    let printed = [0.0, 0.0, 0.0, 0.421, 0.0, 0.149, 0.0, 0.0, 0.0];
    for (i, (x, p)) in x0.iter().zip(printed).enumerate() {
        assert!((x - p).abs() <= 5e-4, "s0[{i}] = {x}, printed {p}");
    }
    // A straight arm reads (0, 0, θ_b): the pose is exactly the mount
    // direction (forward, 45° down) times the arm length.
    let c = RobotinoConfig::default();
    let l = c.pneumatics.rest_lengths_m(&c.arm, &[0.3; 6]);
    let reach = l[0] + l[3] + c.arm.tool_length_m;
    let h = std::f64::consts::FRAC_1_SQRT_2 * reach;
    assert!((x0[3] - (0.15 + h)).abs() < 1e-15);
    assert!((x0[5] - (0.42 - h)).abs() < 1e-15);
    for theta in [1.0, -2.0, 3.1] {
        let pose = c.arm.tcp_pose([0.3, -0.2, theta], &l).unwrap();
        assert!(pose[3].abs() < 1e-14 && pose[4].abs() < 1e-14);
        assert!((pose[5] - theta).abs() < 1e-14);
    }
}

#[test]
fn witness_configurations_reach_both_goals() {
    let c = RobotinoConfig::default();
    for (name, target) in [
        ("mug", &c.targets.mug),
        ("watering can", &c.targets.watering_can),
    ] {
        let pose = c
            .tcp_pose_at_rest(target.witness_base_pose, &target.witness_pressures_bar)
            .unwrap();
        let position_error = dist(&pose[..3], &target.tcp_pose[..3]);
        let angle_error = (3..6)
            .map(|k| wrap_angle(pose[k] - target.tcp_pose[k]).abs())
            .fold(0.0, f64::max);
        println!(
            "{name}: witness pose {pose:.4?}, position error {:.3} mm, worst angle error {:.2e} rad",
            1e3 * position_error,
            angle_error
        );
        // Measured: mug 0.43 mm and 2.7e-4 rad, can 0.59 mm and 9.7e-5 rad
        // (the goals are printed to 1 mm and 1 mrad).
        assert!(position_error <= 1e-3, "{name}: {position_error}");
        assert!(angle_error <= 1e-3, "{name}: {angle_error}");

        // The simulator converges to the static kinematics: from s₀ the base
        // placed at the witness pose, the set-points moved there, 10 s held.
        let mut r = Robotino::new(noise_free(), 0).unwrap();
        let start = RobotinoState::at_rest(&c, target.witness_base_pose, c.initial.pressures_bar);
        r.reset_to(0, start).unwrap();
        for _ in 0..20 {
            let p = r.true_state().pressure_setpoints_bar;
            let mut u = [0.0; ACTION_DIM];
            for j in 0..BELLOWS {
                u[3 + j] = target.witness_pressures_bar[j] - p[j];
            }
            r.step(&u).unwrap();
        }
        let x = r.true_observation().unwrap();
        let settled = dist(&x[3..], &pose);
        assert!(
            settled < 1e-9,
            "{name}: simulator settles {settled} from the static pose"
        );
    }
}

#[test]
fn with_the_base_held_still_no_arm_configuration_reaches_the_mug() {
    // Search the pressure box [0, 1.5]⁶ for the steady-state TCP closest to
    // the mug, base at the start: a 6⁶ grid (0, 0.3, …, 1.5 bar), then compass search (projected
    // on the box) from the 16 best grid points and 16 random starts.
    let c = RobotinoConfig::default();
    let mug = c.targets.mug.tcp_pose;
    let miss = |p: &[f64; 6]| {
        let pose = c.tcp_pose_at_rest(c.initial.base_pose, p).unwrap();
        dist(&pose[..3], &mug[..3])
    };
    let levels: Vec<f64> = (0..6).map(|i| 0.3 * i as f64).collect();
    let mut grid: Vec<(f64, [f64; 6])> = (0..levels.len().pow(6))
        .map(|code| {
            let mut k = code;
            let p: [f64; 6] = std::array::from_fn(|_| {
                let v = levels[k % levels.len()];
                k /= levels.len();
                v
            });
            (miss(&p), p)
        })
        .collect();
    grid.sort_by(|a, b| a.0.total_cmp(&b.0));
    let grid_best = grid[0].0;

    let refine = |mut p: [f64; 6]| {
        let mut best = miss(&p);
        let mut step = 0.25;
        while step > 1e-7 {
            let mut improved = false;
            for j in 0..6 {
                for sign in [-1.0, 1.0] {
                    let mut q = p;
                    q[j] = (q[j] + sign * step).clamp(0.0, 1.5);
                    let m = miss(&q);
                    if m < best {
                        (best, p, improved) = (m, q, true);
                    }
                }
            }
            if !improved {
                step /= 2.0;
            }
        }
        (best, p)
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let starts = grid
        .iter()
        .take(16)
        .map(|(_, p)| *p)
        .chain((0..16).map(|_| std::array::from_fn(|_| rng.gen_range(0.0..=1.5))));
    let (best, p_best) = starts
        .map(refine)
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .unwrap();
    println!("arm-only best miss of the mug: grid {grid_best:.4} m, refined {best:.4} m at p = {p_best:.3?}");
    // Measured: grid 0.3258 m, refined 0.3256 m at p = (0.29, 1.5, 0, 1.5,
    // 1.5, 1.5). The spec's 0.33 m is this to its printed precision.
    assert!(best <= grid_best);
    assert!((0.325..0.335).contains(&best), "best miss {best}");
}

#[test]
fn initial_cost_is_about_1_885() {
    let c = RobotinoConfig::default();
    let cost = TaskCost::new(&c);
    let r = Robotino::new(c, 0).unwrap();
    let c0 = cost.evaluate(&r.true_observation().unwrap());
    println!("initial cost {c0:.5}");
    // Measured 1.88485.
    assert!((c0 - 1.885).abs() < 5e-4, "{c0}");
    let start_to_goal = |t: &Target| dist(&r.true_observation().unwrap()[3..6], &t.tcp_pose[..3]);
    let (mug, can) = (
        start_to_goal(&r.config().targets.mug),
        start_to_goal(&r.config().targets.watering_can),
    );
    println!("start → goal: mug {mug:.3} m, can {can:.3} m");
    // Spec table: 0.47 m and 0.51 m.
    assert!((mug - 0.47).abs() < 5e-3 && (can - 0.51).abs() < 5e-3);
}

// ---------------------------------------------------------------------------
// Dynamics

#[test]
fn a_0_3_bar_step_moves_the_tcp_50_mm_then_1_9_mm() {
    // Noise-free: with the spec's pressure noise on, the TCP jitters by
    // 2–6 mm per step on its own, which would swamp the 1.9 mm.
    let step_moves = |bellow: usize| {
        let mut r = Robotino::new(noise_free(), 0).unwrap();
        let x0 = r.true_observation().unwrap();
        let mut u = [0.0; ACTION_DIM];
        u[3 + bellow] = 0.3;
        r.step(&u).unwrap();
        let x1 = r.true_observation().unwrap();
        r.step(&[0.0; ACTION_DIM]).unwrap();
        let x2 = r.true_observation().unwrap();
        (
            1e3 * dist(tcp_position(&x0), tcp_position(&x1)),
            1e3 * dist(tcp_position(&x1), tcp_position(&x2)),
        )
    };
    for bellow in 0..BELLOWS {
        let (first, second) = step_moves(bellow);
        println!("+0.3 bar on bellow {bellow}: {first:.3} mm, then {second:.3} mm");
        if bellow < 3 {
            // Measured: 49.830 mm then 1.909 mm, every bellow of segment 1.
            // Tolerance ±10 % of the spec's numbers.
            assert!((45.0..=55.0).contains(&first), "{first}");
            assert!((1.71..=2.09).contains(&second), "{second}");
        } else {
            // Segment 2 (shorter, nearer the TCP): 27.156 mm then 1.041 mm.
            assert!((24.0..=30.0).contains(&first), "{first}");
            assert!((0.9..=1.2).contains(&second), "{second}");
        }
    }
}

#[test]
fn pressure_lag_is_exact_and_the_length_lag_converges_in_h() {
    let run = |h_secs: f64| {
        let mut c = noise_free();
        c.h_secs = h_secs;
        let mut r = Robotino::new(c, 0).unwrap();
        r.step(&[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, -0.3])
            .unwrap();
        *r.true_state()
    };
    let coarse = run(0.005);
    // Pressure: p = p_ref + (p₀ − p_ref)·e^{−Δt/τ_p}, whatever the sub-step.
    let p_expected = 0.6 + (0.3 - 0.6) * (-5.0_f64).exp();
    assert!((coarse.pressures_bar[0] - p_expected).abs() < 1e-14);
    assert!((coarse.pressures_bar[5] - 0.3 * (-5.0_f64).exp()).abs() < 1e-14);
    assert!((coarse.pressures_bar[1] - 0.3).abs() < 1e-15);
    // Length: the update is exact for an l_eq(p) linear over each sub-step,
    // so its error is second order in h. Against h = 5 µs:
    let fine = run(5e-6);
    let err = |h| dist(&run(h).lengths_m, &fine.lengths_m);
    let (e1, e2) = (err(0.005), err(0.0025));
    println!("length after one step vs h = 5 µs: {e1:.2e} m at h = 5 ms, {e2:.2e} m at 2.5 ms");
    // Measured 1.05e-7 m (on a 10 mm change) and 2.6e-8 m: order 2.
    assert!(e1 < 2e-7, "{e1}");
    assert!((3.5..4.5).contains(&(e1 / e2)), "order: {e1} / {e2}");
    // The cascade of two equal lags (τ = 0.1 s) leaves (1 + Δt/τ)e^{−Δt/τ}
    // = 4.0 % of the step in a linear system; l_eq is mildly nonlinear.
    let c = RobotinoConfig::default();
    let seg = &c.arm.segments[0];
    let l_eq = |p| c.pneumatics.rest_length_m(seg, p);
    let left = (l_eq(0.6) - coarse.lengths_m[0]) / (l_eq(0.6) - l_eq(0.3));
    println!("length carry-over after one step: {:.2} %", 100.0 * left);
    assert!((left - 6.0 * (-5.0_f64).exp()).abs() < 0.004, "{left}");
}

#[test]
fn hysteresis_plays_1_5_mm_when_on() {
    let mut c = noise_free();
    c.pneumatics.hysteresis.enabled = true;
    let l_eq = |p| c.pneumatics.rest_length_m(&c.arm.segments[0], p);
    let mut r = Robotino::new(c.clone(), 0).unwrap();
    let mut u = [0.0; ACTION_DIM];
    u[3] = 0.3;
    r.step(&u).unwrap();
    for _ in 0..10 {
        r.step(&[0.0; ACTION_DIM]).unwrap();
    }
    // Going up the play output trails the length by w from below …
    let s = r.true_state();
    assert!((s.effective_lengths_m[0] - (l_eq(0.6) - 0.0015)).abs() < 1e-12);
    assert_eq!(s.effective_lengths_m[1], s.lengths_m[1]);
    u[3] = -0.3;
    r.step(&u).unwrap();
    for _ in 0..10 {
        r.step(&[0.0; ACTION_DIM]).unwrap();
    }
    // … and coming back down from above: same pressure, 3 mm apart.
    let s = r.true_state();
    assert!((s.effective_lengths_m[0] - (l_eq(0.3) + 0.0015)).abs() < 1e-12);
    let with = r.true_observation().unwrap();
    let mut off = Robotino::new(noise_free(), 0).unwrap();
    let without = off.true_observation().unwrap();
    let moved = dist(tcp_position(&with), tcp_position(&without));
    println!(
        "TCP offset left by the play after a +0.3/−0.3 bar cycle: {:.3} mm",
        1e3 * moved
    );
    assert!(moved > 1e-3);
    // Off (the default), the same cycle returns to s₀.
    off.step(&[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap();
    off.step(&[0.0, 0.0, 0.0, -0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap();
    for _ in 0..10 {
        off.step(&[0.0; ACTION_DIM]).unwrap();
    }
    assert!(dist(&off.true_observation().unwrap(), &without) < 1e-12);
}

#[test]
fn base_straight_line_and_circle_match_closed_forms() {
    // From rest, 0.1 m/s forward for 5 s: x = v (T − τ(1 − e^{−T/τ})).
    let mut r = Robotino::new(noise_free(), 0).unwrap();
    for _ in 0..10 {
        r.step(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
    }
    let x = r.true_state().base_pose;
    let expected = 0.1 * (5.0 - 0.1 * (1.0 - (-50.0_f64).exp()));
    assert!((x[0] - expected).abs() < 1e-13 && x[1] == 0.0 && x[2] == 0.0);
    // τ_b = 0: the velocity follows the command at once.
    let mut c = noise_free();
    c.base.tau_secs = 0.0;
    let mut r = Robotino::new(c, 0).unwrap();
    r.step(&[0.1, -0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap();
    let x = r.true_state().base_pose;
    assert!((x[0] - 0.05).abs() < 1e-15 && (x[1] + 0.025).abs() < 1e-15);

    // Already moving at (v, 0, ω): a circle of radius v/ω.
    let c = noise_free();
    let (v, w) = (0.1, 0.3);
    let mut start = RobotinoState::initial(&c);
    start.base_velocity = [v, 0.0, w];
    let mut r = Robotino::new(c, 0).unwrap();
    r.reset_to(0, start).unwrap();
    for _ in 0..10 {
        r.step(&[v, 0.0, w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    }
    let x = r.true_state().base_pose;
    let t = 5.0;
    let circle = [
        (v / w) * (w * t).sin(),
        (v / w) * (1.0 - (w * t).cos()),
        w * t,
    ];
    let err = dist(&x[..2], &circle[..2]);
    println!("circle of 5 s: position error {err:.2e} m");
    // Midpoint heading: the chord of each 5 ms sub-step is short by
    // (ωh)²/24, 4.7e-8 m over the 0.5 m path. Using the start heading of
    // each sub-step instead would be off by ~4e-4 m.
    assert!(err < 1e-7, "{err}");
    assert!((x[2] - circle[2]).abs() < 1e-12);
    // The TCP follows the base rigidly: a straight arm reads yaw = θ_b.
    let obs = r.true_observation().unwrap();
    assert!((obs[state_index::YAW] - obs[state_index::THETA_B]).abs() < 1e-12);
    let expected_tcp = world_from_base(x)
        * nalgebra::Point3::new(0.421_399_167_701_361_2, 0.0, 0.148_600_832_298_638_85);
    assert!(dist(tcp_position(&obs), expected_tcp.coords.as_slice()) < 1e-12);
}

#[test]
fn angles_are_wrapped_in_state_and_observation() {
    let c = RobotinoConfig::default();
    let mut r = Robotino::new(c.clone(), 9).unwrap();
    let start = RobotinoState::at_rest(&c, [0.0, 0.0, 3.1], c.initial.pressures_bar);
    r.reset_to(9, start).unwrap();
    let mut crossed = false;
    for _ in 0..8 {
        let out = r
            .step(&[0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
        for i in state_index::ANGLES {
            let a = out.observation[i];
            assert!(
                a > -std::f64::consts::PI && a <= std::f64::consts::PI,
                "x[{i}] = {a}"
            );
        }
        crossed |= r.true_state().base_pose[2] < 0.0;
    }
    assert!(crossed, "the heading should have wrapped past π");
}

// ---------------------------------------------------------------------------
// Noise

#[test]
fn slip_pressure_and_tracking_noise_have_their_spec_deviations() {
    // Wheel slip: one step from rest at full speed on each axis; the
    // displacement is `(1 + ε)` times the noise-free one. N = 2000 episodes,
    // the standard error of a standard deviation is σ/sqrt(2N) = 1.6 %, so
    // 4 standard errors = 6.3 %.
    let n = 2000;
    let mut c = noise_free();
    c.base.slip_std = 0.03;
    let mut r = Robotino::new(c, 0).unwrap();
    let full = 0.1 * (0.5 - 0.1 * (1.0 - (-5.0_f64).exp()));
    let mut eps = Vec::with_capacity(n);
    for seed in 0..n as u64 {
        r.reset(seed).unwrap();
        r.step(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
        eps.push(r.true_state().base_pose[0] / full - 1.0);
    }
    let sd = std_dev(&eps);
    println!("slip: sd {sd:.5} (spec 0.03), mean {:.5}", mean(&eps));
    assert!(
        (sd - 0.03).abs() < 4.0 * 0.03 / (2.0 * n as f64).sqrt(),
        "{sd}"
    );
    assert!(mean(&eps).abs() < 4.0 * 0.03 / (n as f64).sqrt());

    // Pressure noise: at rest the deviation p − p_ref is stationary with
    // sd σ / sqrt(1 − e^{−2h/τ_p}) = 0.00648 bar; samples 0.5 s apart are
    // independent to e^{−5}. 400 steps × 6 bellows.
    let mut c = noise_free();
    c.pneumatics.pressure_noise_std_bar = 0.002;
    let mut r = Robotino::new(c, 1).unwrap();
    let mut dev = Vec::new();
    for _ in 0..400 {
        r.step(&[0.0; ACTION_DIM]).unwrap();
        let s = r.true_state();
        dev.extend(
            s.pressures_bar
                .iter()
                .zip(&s.pressure_setpoints_bar)
                .map(|(p, q)| p - q),
        );
    }
    let expected = 0.002 / (1.0 - (-0.1_f64).exp()).sqrt();
    let sd = std_dev(&dev);
    println!("pressure noise: sd {sd:.5} bar, expected {expected:.5}");
    assert!(
        (sd / expected - 1.0).abs() < 4.0 / (2.0 * dev.len() as f64).sqrt(),
        "{sd}"
    );

    // Tracking noise: observation minus truth at reset, per component.
    let mut r = Robotino::new(RobotinoConfig::default(), 0).unwrap();
    let truth = r.true_observation().unwrap();
    let mut samples = vec![Vec::new(); STATE_DIM];
    for seed in 0..n as u64 {
        let x = r.reset(seed).unwrap();
        for (i, s) in samples.iter_mut().enumerate() {
            s.push(wrap_angle(x[i] - truth[i]));
        }
    }
    let spec = [
        0.003, 0.003, 0.005, 0.005, 0.005, 0.005, 0.0175, 0.0175, 0.0175,
    ];
    for (i, (s, sigma)) in samples.iter().zip(spec).enumerate() {
        let sd = std_dev(s);
        assert!(
            (sd / sigma - 1.0).abs() < 4.0 / (2.0 * n as f64).sqrt(),
            "{}: sd {sd}, spec {sigma}",
            STATE_NAMES[i]
        );
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn std_dev(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

// ---------------------------------------------------------------------------
// Determinism and the protocol's random rollouts

fn random_rollout(seed: u64, steps: usize) -> (Vec<[f64; STATE_DIM]>, Vec<[f64; STATE_DIM]>) {
    let mut r = Robotino::new(RobotinoConfig::default(), seed).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
    let bounds = r.action_bounds();
    let mut observed = vec![r.reset(seed).unwrap()];
    let mut truth = vec![r.true_observation().unwrap()];
    for _ in 0..steps {
        let u = uniform_action(&mut rng, &bounds);
        let out = r.step(&u).unwrap();
        // Within bounds: applied as is, except where a set-point saturates.
        assert_eq!(out.applied_action[..3], u[..3]);
        for j in 0..BELLOWS {
            let p = r.true_state().pressure_setpoints_bar[j];
            assert!(out.applied_action[3 + j] == u[3 + j] || p == 0.0 || p == 1.5);
        }
        observed.push(out.observation);
        truth.push(r.true_observation().unwrap());
    }
    (observed, truth)
}

#[test]
fn same_seed_same_episode_different_seed_different_noise() {
    let (a, _) = random_rollout(4, 30);
    let (b, _) = random_rollout(4, 30);
    assert_eq!(a, b);
    let mut r = Robotino::new(RobotinoConfig::default(), 4).unwrap();
    let first = r.reset(4).unwrap();
    assert_eq!(first, a[0]);
    r.step(&[0.1; ACTION_DIM]).unwrap();
    assert_eq!(
        r.reset(4).unwrap(),
        first,
        "reset(seed) restarts the stream"
    );
    assert_ne!(r.reset(5).unwrap(), first);
    // The same actions with another seed: a different episode.
    let mut r4 = Robotino::new(RobotinoConfig::default(), 4).unwrap();
    let mut r5 = Robotino::new(RobotinoConfig::default(), 5).unwrap();
    let u = [0.05, -0.05, 0.1, 0.2, -0.1, 0.0, 0.1, 0.0, -0.2];
    let (o4, o5) = (r4.step(&u).unwrap(), r5.step(&u).unwrap());
    assert_ne!(r4.true_state(), r5.true_state());
    assert_ne!(o4.observation, o5.observation);
    assert_eq!(o4.applied_action, o5.applied_action);
}

#[test]
fn four_random_rollouts_move_the_base_as_in_the_prototype() {
    let mug = RobotinoConfig::default().targets.mug.tcp_pose;
    for seed in 0..4 {
        let (_, truth) = random_rollout(seed, 30);
        let base_moved = dist(&truth[30][..2], &truth[0][..2]);
        let farthest = truth
            .iter()
            .map(|x| dist(&x[..2], &truth[0][..2]))
            .fold(0.0, f64::max);
        let closest = truth
            .iter()
            .map(|x| dist(tcp_position(x), &mug[..3]))
            .fold(f64::INFINITY, f64::min);
        println!(
            "random rollout {seed}: base moved {base_moved:.3} m (farthest {farthest:.3} m), \
             closest to the mug {closest:.3} m"
        );
        // Prototype: 0.17–0.40 m and 0.21–0.47 m. Ours, seeds 0..4: moved
        // 0.080–0.315 m (farthest 0.156–0.324 m), closest 0.239–0.405 m.
        // Bounds loose per rollout, tight on the mean below.
        assert!((0.02..0.7).contains(&base_moved), "{base_moved}");
        assert!((0.1..0.6).contains(&closest), "{closest}");
    }
    // The base is a random walk: 30 steps of Δ = 0.5 s at velocities
    // uniform in ±0.1 m/s per axis (variance 0.1²/3; slip multiplies it by
    // 1 + 0.03²). Through the lag τ = 0.1 s, the command of step k adds
    // g_k = Δ − τ(e^{−(T − t_k − Δ)/τ} − e^{−(T − t_k)/τ}) times itself to
    // the displacement (0.4007 for the last step, 0.5 for early ones), so
    // E|Δ|² = 2 · 0.1²/3 · (1 + 0.03²) · Σ g_k² = 0.04944 m² (RMS 0.222 m);
    // turning within a step lowers it by < 0.1 %. |Δ|² is ≈ σ²χ²₂, relative
    // sd 1: with 1000 rollouts 4 standard errors ≈ 12 %.
    let n = 1000;
    let sq: Vec<f64> = (0..n)
        .map(|k| {
            let (_, truth) = random_rollout(100 + k, 30);
            dist(&truth[30][..2], &truth[0][..2]).powi(2)
        })
        .collect();
    let m = mean(&sq);
    let se = std_dev(&sq) / (n as f64).sqrt();
    let (dt, tau, horizon) = (0.5_f64, 0.1_f64, 30.0 * 0.5);
    let sum_g2: f64 = (0..30)
        .map(|k| {
            let t_k = k as f64 * dt;
            let g =
                dt - tau * ((-(horizon - t_k - dt) / tau).exp() - (-(horizon - t_k) / tau).exp());
            g * g
        })
        .sum();
    let expected = 2.0 * 0.01 / 3.0 * (1.0 + 0.03 * 0.03) * sum_g2;
    println!("E|Δbase|² over {n} rollouts: {m:.5} ± {se:.5} m², expected {expected:.5}");
    assert!((m - expected).abs() < 4.0 * se, "{m} vs {expected} ± {se}");
}

#[test]
fn an_oracle_reading_the_hidden_state_reaches_the_mug_in_10_s() {
    // Drives the base to the witness pose (proportional, 1.5/s) and the
    // set-points to the witness pressures (±0.3 bar a step), 20 steps, all
    // noise on. Prototype: ~10 mm error.
    let c = RobotinoConfig::default();
    let target = c.targets.mug.clone();
    let mut errors = Vec::new();
    for seed in 0..8 {
        let mut r = Robotino::new(c.clone(), seed).unwrap();
        for _ in 0..20 {
            let s = *r.true_state();
            let [xb, yb, th] = s.base_pose;
            let [xw, yw, tw] = target.witness_base_pose;
            let (sin, cos) = th.sin_cos();
            let (ex, ey) = (xw - xb, yw - yb);
            let mut u = [0.0; ACTION_DIM];
            u[0] = 1.5 * (cos * ex + sin * ey);
            u[1] = 1.5 * (-sin * ex + cos * ey);
            u[2] = 1.5 * wrap_angle(tw - th);
            for j in 0..BELLOWS {
                u[3 + j] = target.witness_pressures_bar[j] - s.pressure_setpoints_bar[j];
            }
            r.step(&u).unwrap();
        }
        let x = r.true_observation().unwrap();
        errors.push(dist(tcp_position(&x), &target.tcp_pose[..3]));
    }
    println!(
        "oracle, TCP error after 10 s (mm): {:.1?}",
        errors.iter().map(|e| 1e3 * e).collect::<Vec<_>>()
    );
    // Measured, seeds 0..8: 0.9–3.3 mm.
    let worst = errors.iter().copied().fold(0.0, f64::max);
    assert!(worst < 0.010, "{worst}");
}
