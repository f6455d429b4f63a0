//! Costs of the angle-augmented state.

use faer::{Col, ColRef, Mat, MatRef};

use super::joint::{local_seed, Block, Joint};
use super::plant::check_indices;
use super::PropagateError;
use crate::cost::{Cost, CostError, CostMoments};
use crate::linalg::vec_index;
use crate::squash::TrigAugment;

/// A cost of the angle-augmented state `[x, sin x_{a_1}, cos x_{a_1}, ...]`
/// seen as a cost of `x` (PILCO's `loss_pendulum`, `loss_cp`, ...: a
/// saturating cost on the sine and cosine of an angle).
///
/// The augmented distribution is moment matched with [`TrigAugment`] and
/// the inner cost's derivatives are pulled back to `(m, s)` by the chain
/// rule. [`Cost::expected_with_variance`] is the default (no variance).
#[derive(Debug, Clone)]
pub struct AugmentedCost<C> {
    state_dim: usize,
    trig: TrigAugment,
    inner: C,
}

impl<C: Cost> AugmentedCost<C> {
    /// `inner` on the augmented state of a `state_dim`-dimensional state with
    /// `angles` (0-based, distinct, non-empty); `inner.dim()` must be
    /// `state_dim + 2 * angles.len()`.
    pub fn new(state_dim: usize, angles: Vec<usize>, inner: C) -> Result<Self, PropagateError> {
        check_indices("angles", &angles, state_dim.max(1))?;
        let aug = state_dim + 2 * angles.len();
        if inner.dim() != aug {
            return Err(PropagateError::Dimension(format!(
                "the inner cost is on {} dimensions, the augmented state has {aug}",
                inner.dim()
            )));
        }
        let n = angles.len();
        let trig = TrigAugment::new(state_dim, angles, vec![1.0; n])?;
        Ok(Self {
            state_dim,
            trig,
            inner,
        })
    }

    /// The cost of the augmented state.
    pub fn inner(&self) -> &C {
        &self.inner
    }

    fn check(&self, m: ColRef<'_, f64>, s: Option<MatRef<'_, f64>>) -> Result<(), CostError> {
        let d = self.state_dim;
        if m.nrows() != d {
            return Err(CostError::DimensionMismatch {
                what: "input mean",
                expected: d,
                found: m.nrows(),
            });
        }
        for row in 0..d {
            if !m[row].is_finite() {
                return Err(CostError::NonFinite {
                    what: "input mean",
                    row,
                    col: 0,
                    value: m[row],
                });
            }
        }
        if let Some(s) = s {
            if s.nrows() != d || s.ncols() != d {
                return Err(CostError::DimensionMismatch {
                    what: "input covariance",
                    expected: d,
                    found: if s.nrows() != d { s.nrows() } else { s.ncols() },
                });
            }
            for col in 0..d {
                for row in 0..d {
                    if !s[(row, col)].is_finite() {
                        return Err(CostError::NonFinite {
                            what: "input covariance",
                            row,
                            col,
                            value: s[(row, col)],
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// The augmentation cannot fail once the input is checked; should it, the
/// failure is reported against the augmented state.
fn augmentation_failed(expected: usize, found: usize) -> CostError {
    CostError::DimensionMismatch {
        what: "angle-augmented state",
        expected,
        found,
    }
}

impl<C: Cost> Cost for AugmentedCost<C> {
    fn dim(&self) -> usize {
        self.state_dim
    }

    fn value(&self, x: ColRef<'_, f64>) -> Result<f64, CostError> {
        self.check(x, None)?;
        let d = self.state_dim;
        let aug = self.inner.dim();
        let f = self
            .trig
            .apply(x)
            .map_err(|_| augmentation_failed(aug, d))?;
        let z = Col::from_fn(aug, |i| if i < d { x[i] } else { f[i - d] });
        self.inner.value(z.as_ref())
    }

    fn expected(&self, m: ColRef<'_, f64>, s: MatRef<'_, f64>) -> Result<CostMoments, CostError> {
        self.check(m, Some(s))?;
        let d = self.state_dim;
        let aug = self.inner.dim();
        let mv: Vec<f64> = (0..d).map(|i| m[i]).collect();
        let (sm_seed, ss_seed) = local_seed(d, 0);
        let mut joint = Joint::new(aug, &mv, s, Some((sm_seed.as_ref(), ss_seed.as_ref())));
        let sm = self
            .trig
            .moments(m, s)
            .map_err(|_| augmentation_failed(aug, d))?;
        let inputs: Vec<usize> = (0..d).collect();
        joint
            .append(
                &inputs,
                &Block::from_squash("angle augmentation", &sm, true),
            )
            .map_err(|_| augmentation_failed(aug, joint.len))?;
        let inner = self
            .inner
            .expected(ColRef::from_slice(&joint.mean), joint.cov.as_ref())?;
        let t = joint
            .tan
            .as_ref()
            .ok_or_else(|| augmentation_failed(aug, joint.len))?;
        let k = d + d * d;
        let mut g = vec![0.0; k];
        for (q, gq) in g.iter_mut().enumerate() {
            let mut v = 0.0;
            for a in 0..aug {
                v += inner.dmean_dm[a] * t.dmean[(a, q)];
            }
            for b in 0..aug {
                for a in 0..aug {
                    v += inner.dmean_ds[(a, b)] * t.dcov[(vec_index(a, b, aug), q)];
                }
            }
            *gq = v;
        }
        Ok(CostMoments {
            mean: inner.mean,
            dmean_dm: Col::from_fn(d, |i| g[i]),
            dmean_ds: Mat::from_fn(d, d, |a, b| g[d + vec_index(a, b, d)]),
            variance: None,
        })
    }
}
