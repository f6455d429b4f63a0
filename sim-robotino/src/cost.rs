//! The grasping task's cost: a wide plus a peaked saturating cost on the TCP
//! pose error.

use crate::config::RobotinoConfig;
use crate::kinematics::wrap_angle;
use crate::robotino::STATE_DIM;

/// `c(x) = c_wide + c_peak`, each `1 − exp(−½ eᵀ W e)` with `e` the TCP
/// pose error `(x, y, z, roll, pitch, yaw) − g` (angle errors wrapped to
/// (−π, π]) and `W = diag(1 / width²)`; the base dimensions have weight 0.
/// In [0, 2): ≈ 1.885 at s₀ for the mug, 0 at the goal.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskCost {
    goal_tcp: [f64; 6],
    wide_weights: [f64; 6],
    peak_weights: [f64; 6],
}

impl TaskCost {
    /// The cost of the configuration: its target ([`RobotinoConfig::goal`])
    /// and widths.
    pub fn new(config: &RobotinoConfig) -> Self {
        let weights = |widths: [f64; 6]| widths.map(|w| 1.0 / (w * w));
        Self {
            goal_tcp: config.goal().tcp_pose,
            wide_weights: weights(config.cost.wide_widths),
            peak_weights: weights(config.cost.peak_widths),
        }
    }

    /// The cost of a state (true or observed).
    pub fn evaluate(&self, state: &[f64; STATE_DIM]) -> f64 {
        let e = self.tcp_error(state);
        saturating(&self.wide_weights, &e) + saturating(&self.peak_weights, &e)
    }

    /// [`TaskCost::evaluate`] for a slice: NaN unless it has 9 entries, so
    /// a malformed state makes a rollout invalid rather than silently
    /// scored. For `bus::CostFn`.
    pub fn evaluate_slice(&self, state: &[f64]) -> f64 {
        <&[f64; STATE_DIM]>::try_from(state).map_or(f64::NAN, |s| self.evaluate(s))
    }

    /// TCP pose error `(x, y, z, roll, pitch, yaw) − g`, angles wrapped to
    /// (−π, π].
    pub fn tcp_error(&self, state: &[f64; STATE_DIM]) -> [f64; 6] {
        std::array::from_fn(|k| {
            let e = state[3 + k] - self.goal_tcp[k];
            if k >= 3 {
                wrap_angle(e)
            } else {
                e
            }
        })
    }

    /// The goal as a 9-D state, for building the learner's cost: the base
    /// entries are 0 (their weight is 0).
    pub fn goal_state(&self) -> [f64; STATE_DIM] {
        pad(self.goal_tcp)
    }

    /// Diagonal of `W_wide` over the 9-D state (base entries 0).
    pub fn wide_weights(&self) -> [f64; STATE_DIM] {
        pad(self.wide_weights)
    }

    /// Diagonal of `W_peak` over the 9-D state (base entries 0).
    pub fn peak_weights(&self) -> [f64; STATE_DIM] {
        pad(self.peak_weights)
    }
}

fn pad(tcp: [f64; 6]) -> [f64; STATE_DIM] {
    let mut out = [0.0; STATE_DIM];
    out[3..].copy_from_slice(&tcp);
    out
}

fn saturating(weights: &[f64; 6], e: &[f64; 6]) -> f64 {
    let quad: f64 = weights.iter().zip(e).map(|(w, e)| w * e * e).sum();
    // 1 − e^{−x} without cancellation near the goal.
    -(-0.5 * quad).exp_m1()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TargetId;
    use std::f64::consts::PI;

    #[test]
    fn zero_at_the_goal_saturates_far_away_and_ignores_the_base() {
        let config = RobotinoConfig::default();
        let cost = TaskCost::new(&config);
        let mut x = cost.goal_state();
        assert_eq!(cost.evaluate(&x), 0.0);
        x[0] = 5.0;
        x[1] = -3.0;
        x[2] = 2.0;
        assert_eq!(cost.evaluate(&x), 0.0);
        x[3] += 10.0;
        assert!((cost.evaluate(&x) - 2.0).abs() < 1e-12);
        assert!(cost.evaluate_slice(&x[..8]).is_nan());
        assert_eq!(cost.evaluate_slice(&x), cost.evaluate(&x));
    }

    #[test]
    fn one_dimension_matches_the_closed_form_and_angles_wrap() {
        let mut config = RobotinoConfig::default();
        config.cost.target = TargetId::WateringCan;
        let cost = TaskCost::new(&config);
        let g = cost.goal_state();
        assert_eq!(g[3..], config.targets.watering_can.tcp_pose);
        let mut x = g;
        x[4] += 0.1;
        let expected =
            (1.0 - (-0.5_f64 * 0.01 / 0.0625).exp()) + (1.0 - (-0.5_f64 * 0.01 / 0.0025).exp());
        assert!((cost.evaluate(&x) - expected).abs() < 1e-15);
        // A yaw error of 2π − 0.1 is an error of −0.1.
        let mut a = g;
        a[8] += 2.0 * PI - 0.1;
        let mut b = g;
        b[8] -= 0.1;
        assert!((cost.evaluate(&a) - cost.evaluate(&b)).abs() < 1e-14);
        assert_eq!(cost.wide_weights()[..3], [0.0; 3]);
        assert!((cost.wide_weights()[3] - 16.0).abs() < 1e-12);
        assert!((cost.peak_weights()[8] - 25.0).abs() < 1e-12);
    }
}
