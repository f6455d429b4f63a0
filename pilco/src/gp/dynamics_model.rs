//! [`DynamicsModel`]: the full or the sparse GP behind one type, so that a
//! caller (the learner) can switch between them by data size while
//! propagation and the policy gradient see one [`crate::propagate::Dynamics`].

use faer::Mat;

use super::moments::GpParts;
use super::{GpModel, MeanKind, OutputHyper, SparseGpModel};

/// A trained GP dynamics model, full or sparse (FITC).
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum DynamicsModel {
    /// The full GP.
    Full(GpModel),
    /// The FITC sparse GP.
    Sparse(SparseGpModel),
}

impl From<GpModel> for DynamicsModel {
    fn from(m: GpModel) -> Self {
        DynamicsModel::Full(m)
    }
}

impl From<SparseGpModel> for DynamicsModel {
    fn from(m: SparseGpModel) -> Self {
        DynamicsModel::Sparse(m)
    }
}

impl DynamicsModel {
    /// `"full"` or `"sparse"`.
    pub fn kind(&self) -> &'static str {
        match self {
            DynamicsModel::Full(_) => "full",
            DynamicsModel::Sparse(_) => "sparse",
        }
    }
    /// Number of inducing inputs (support points) of a sparse model; `None`
    /// for the full GP.
    pub fn inducing(&self) -> Option<usize> {
        match self {
            DynamicsModel::Full(_) => None,
            DynamicsModel::Sparse(m) => Some(m.support_len()),
        }
    }
    /// The parts moment matching runs on.
    pub fn parts(&self) -> GpParts<'_> {
        match self {
            DynamicsModel::Full(m) => m.parts(),
            DynamicsModel::Sparse(m) => m.parts(),
        }
    }
    /// Training inputs (`n x D`).
    pub fn inputs(&self) -> &Mat<f64> {
        match self {
            DynamicsModel::Full(m) => m.inputs(),
            DynamicsModel::Sparse(m) => m.inputs(),
        }
    }
    /// Training targets (`n x E`).
    pub fn targets(&self) -> &Mat<f64> {
        match self {
            DynamicsModel::Full(m) => m.targets(),
            DynamicsModel::Sparse(m) => m.targets(),
        }
    }
    /// Hyperparameters, one entry per output.
    pub fn hypers(&self) -> &[OutputHyper] {
        match self {
            DynamicsModel::Full(m) => m.hypers(),
            DynamicsModel::Sparse(m) => m.hypers(),
        }
    }
    /// Mean family.
    pub fn mean_kind(&self) -> MeanKind {
        match self {
            DynamicsModel::Full(m) => m.mean_kind(),
            DynamicsModel::Sparse(m) => m.mean_kind(),
        }
    }
    /// Number of training points.
    pub fn n(&self) -> usize {
        self.inputs().nrows()
    }
    /// Input dimension D.
    pub fn input_dim(&self) -> usize {
        self.inputs().ncols()
    }
    /// Output dimension E.
    pub fn output_dim(&self) -> usize {
        self.targets().ncols()
    }
    /// Predictive mean and latent variance at a deterministic input.
    pub fn predict(&self, x: &[f64]) -> Result<(Vec<f64>, Vec<f64>), super::GpError> {
        match self {
            DynamicsModel::Full(m) => m.predict(x),
            DynamicsModel::Sparse(m) => m.predict(x),
        }
    }
}
