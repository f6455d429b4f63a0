//! Helpers shared by the integration tests: reference-file loading and
//! error measures.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use faer::Mat;
use serde_json::Value;

/// Parse a reference file of `../shared/reference/` (relative to the workspace root).
pub fn reference(rel: &str) -> Value {
    let path = format!(
        "{}/../../shared/reference/{rel}",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {path}: {e}"))
}

/// A JSON matrix (list of rows) or a flat list (one column) as a Mat.
pub fn mat(v: &Value) -> Mat<f64> {
    let rows = v.as_array().expect("array");
    if rows.is_empty() {
        return Mat::zeros(0, 0);
    }
    if rows[0].is_array() {
        let r = rows.len();
        let c = rows[0].as_array().unwrap().len();
        Mat::from_fn(r, c, |i, j| rows[i][j].as_f64().expect("number"))
    } else {
        Mat::from_fn(rows.len(), 1, |i, _| rows[i].as_f64().expect("number"))
    }
}

/// A JSON vector (flat list, or a 1 x n / n x 1 matrix) as a Vec.
pub fn vector(v: &Value) -> Vec<f64> {
    let m = mat(v);
    if m.ncols() == 1 {
        (0..m.nrows()).map(|i| m[(i, 0)]).collect()
    } else {
        assert_eq!(m.nrows(), 1, "not a vector");
        (0..m.ncols()).map(|j| m[(0, j)]).collect()
    }
}

/// `max |a - b| / max |b|` (the measure the reference files use).
pub fn rel_err(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    assert_eq!(
        (a.nrows(), a.ncols()),
        (b.nrows(), b.ncols()),
        "shape mismatch"
    );
    let mut num = 0.0_f64;
    let mut den = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            num = num.max((a[(i, j)] - b[(i, j)]).abs());
            den = den.max(b[(i, j)].abs());
        }
    }
    if den == 0.0 {
        num
    } else {
        num / den
    }
}

/// A vector as an n x 1 Mat.
pub fn col(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), 1, |i, _| v[i])
}

/// Symmetrise the columns of a Jacobian w.r.t. a d x d matrix: 0.5 (d(:,ab) + d(:,ba)).
pub fn sym_cols(m: &Mat<f64>, d: usize) -> Mat<f64> {
    let mut out = m.clone();
    pilco::linalg::symmetrise_cov_columns(&mut out, d);
    out
}

pub mod random;
