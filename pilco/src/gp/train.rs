//! Hyperparameter training (in progress).
