//! The transitions the model is trained on: `x̃_t = (x_t, u_t) → x_{t+1}`.

use bus::RolloutMsg;
use faer::Mat;
use thiserror::Error;

/// A rollout that does not fit the dataset.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// A state or action has the wrong length.
    #[error(
        "rollout of episode {episode}: {what} {index} has {found} entries, expected {expected}"
    )]
    Dimension {
        /// Episode of the rollout.
        episode: u64,
        /// `state` or `action`.
        what: &'static str,
        /// Index in the rollout.
        index: usize,
        /// Expected length.
        expected: usize,
        /// Length found.
        found: usize,
    },
    /// The rollout does not hold one more state than actions.
    #[error("rollout of episode {episode} has {states} states for {actions} actions")]
    Shape {
        /// Episode of the rollout.
        episode: u64,
        /// States.
        states: usize,
        /// Actions.
        actions: usize,
    },
}

/// All transitions so far, in arrival order.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    state_dim: usize,
    action_dim: usize,
    /// Rows `(x_t, u_t)`.
    inputs: Vec<Vec<f64>>,
    /// Rows `x_{t+1}`.
    targets: Vec<Vec<f64>>,
}

impl Dataset {
    /// An empty dataset for a plant of these dimensions.
    pub fn new(state_dim: usize, action_dim: usize) -> Self {
        Dataset {
            state_dim,
            action_dim,
            inputs: Vec::new(),
            targets: Vec::new(),
        }
    }

    /// Adds the `H` transitions of a rollout (all or none).
    pub fn add_rollout(&mut self, rollout: &RolloutMsg) -> Result<usize, DatasetError> {
        self.check_rollout(rollout)?;
        for (t, u) in rollout.actions_applied.iter().enumerate() {
            let mut row = rollout.states[t].clone();
            row.extend_from_slice(u);
            self.inputs.push(row);
            self.targets.push(rollout.states[t + 1].clone());
        }
        Ok(rollout.actions_applied.len())
    }

    /// Whether [`Dataset::add_rollout`] would take `rollout` (its shape and
    /// dimensions), without adding it.
    pub fn check_rollout(&self, rollout: &RolloutMsg) -> Result<(), DatasetError> {
        let (d, f) = (self.state_dim, self.action_dim);
        let episode = rollout.episode;
        if rollout.states.len() != rollout.actions_applied.len() + 1 {
            return Err(DatasetError::Shape {
                episode,
                states: rollout.states.len(),
                actions: rollout.actions_applied.len(),
            });
        }
        for (index, x) in rollout.states.iter().enumerate() {
            if x.len() != d {
                return Err(DatasetError::Dimension {
                    episode,
                    what: "state",
                    index,
                    expected: d,
                    found: x.len(),
                });
            }
        }
        for (index, u) in rollout.actions_applied.iter().enumerate() {
            if u.len() != f {
                return Err(DatasetError::Dimension {
                    episode,
                    what: "action",
                    index,
                    expected: f,
                    found: u.len(),
                });
            }
        }
        Ok(())
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.inputs.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.inputs.is_empty()
    }

    /// State dimension.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The states `x_t` of the transitions.
    pub fn states(&self) -> impl Iterator<Item = &[f64]> {
        self.inputs.iter().map(|row| &row[..self.state_dim])
    }

    /// `(inputs n x (D + F), targets n x D)`.
    pub fn matrices(&self) -> (Mat<f64>, Mat<f64>) {
        let n = self.len();
        let inputs = Mat::from_fn(n, self.state_dim + self.action_dim, |i, j| {
            self.inputs[i][j]
        });
        let targets = Mat::from_fn(n, self.state_dim, |i, j| self.targets[i][j]);
        (inputs, targets)
    }

    /// Sample standard deviation (`n - 1`) of each state dimension over the
    /// transitions' states, or 1 where it is zero or undefined.
    pub fn state_std(&self) -> Vec<f64> {
        let n = self.len();
        (0..self.state_dim)
            .map(|j| {
                if n < 2 {
                    return 1.0;
                }
                let mean = self.inputs.iter().map(|r| r[j]).sum::<f64>() / n as f64;
                let var = self
                    .inputs
                    .iter()
                    .map(|r| (r[j] - mean).powi(2))
                    .sum::<f64>()
                    / (n - 1) as f64;
                let std = var.sqrt();
                if std > 0.0 && std.is_finite() {
                    std
                } else {
                    1.0
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(states: Vec<Vec<f64>>, actions: Vec<Vec<f64>>) -> RolloutMsg {
        let n = states.len();
        RolloutMsg {
            episode: 4,
            policy_version: 0,
            states,
            actions_applied: actions,
            late_steps: 0,
            step_costs: vec![0.0; n],
            cost: 0.0,
        }
    }

    #[test]
    fn transitions_pair_state_and_action_with_the_next_state() {
        let mut d = Dataset::new(2, 1);
        let r = rollout(
            vec![vec![0.0, 1.0], vec![2.0, 3.0], vec![4.0, 5.0]],
            vec![vec![10.0], vec![11.0]],
        );
        assert_eq!(d.add_rollout(&r).unwrap(), 2);
        let (x, y) = d.matrices();
        assert_eq!((x.nrows(), x.ncols(), y.ncols()), (2, 3, 2));
        assert_eq!((x[(1, 0)], x[(1, 1)], x[(1, 2)]), (2.0, 3.0, 11.0));
        assert_eq!((y[(1, 0)], y[(1, 1)]), (4.0, 5.0));
        assert_eq!(
            d.states().collect::<Vec<_>>(),
            vec![&[0.0, 1.0][..], &[2.0, 3.0]]
        );
        let std = d.state_std();
        assert!((std[0] - 2f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn bad_rollouts_add_nothing() {
        let mut d = Dataset::new(2, 1);
        let r = rollout(vec![vec![0.0, 1.0], vec![2.0]], vec![vec![10.0]]);
        assert!(matches!(
            d.add_rollout(&r),
            Err(DatasetError::Dimension {
                what: "state",
                index: 1,
                ..
            })
        ));
        let r = rollout(vec![vec![0.0, 1.0]], vec![vec![10.0]]);
        assert!(matches!(d.add_rollout(&r), Err(DatasetError::Shape { .. })));
        assert!(d.is_empty());
    }
}
