//! Helpers shared by the integration tests: reference-file loading and
//! parsing, matrix helpers and error measures; [`monte_carlo`] and
//! [`finite_diff`] hold the sampling and stencil harnesses, [`random`] the
//! random problems.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use faer::{Col, Mat, MatRef};
use serde_json::Value;

/// Parse a reference file of `pilco/tests/data/` (see its README for where
/// each file comes from), e.g. `reference("pilco-matlab/controllers.json")`.
pub fn reference(rel: &str) -> Value {
    let path = format!("{}/tests/data/{rel}", env!("CARGO_MANIFEST_DIR"));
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

/// A JSON matrix (list of rows, a flat list or a number) of shape `shape`
/// (an entry of a reference file's `x_shapes`, `[rows, cols]`).
pub fn shaped(value: &Value, shape: &Value) -> Mat<f64> {
    let rows = shape[0].as_u64().expect("shape") as usize;
    let cols = shape[1].as_u64().expect("shape") as usize;
    let mut flat = Vec::with_capacity(rows * cols);
    match value {
        Value::Number(x) => flat.push(x.as_f64().expect("number")),
        Value::Array(items) => {
            for item in items {
                match item {
                    Value::Array(row) => {
                        flat.extend(row.iter().map(|x| x.as_f64().expect("number")));
                    }
                    x => flat.push(x.as_f64().expect("number")),
                }
            }
        }
        _ => panic!("not a matrix: {value}"),
    }
    assert_eq!(flat.len(), rows * cols, "size of {value}");
    // Lists of rows are row-major; a flat list is a row or column vector,
    // for which both orders agree.
    Mat::from_fn(rows, cols, |i, j| flat[i * cols + j])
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

/// [`rel_err`] of `ours` against `reference`, both named `name` in the
/// messages, with a reference that must not be all zeros.
pub fn rel_err_named(name: &str, ours: MatRef<'_, f64>, reference: MatRef<'_, f64>) -> f64 {
    assert_eq!(
        (ours.nrows(), ours.ncols()),
        (reference.nrows(), reference.ncols()),
        "shape of {name}"
    );
    let mut scale = 0.0_f64;
    let mut err = 0.0_f64;
    for j in 0..ours.ncols() {
        for i in 0..ours.nrows() {
            scale = scale.max(reference[(i, j)].abs());
            err = err.max((ours[(i, j)] - reference[(i, j)]).abs());
        }
    }
    assert!(scale > 0.0, "{name}: reference is all zeros");
    err / scale
}

/// A vector as an n x 1 Mat.
pub fn col(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), 1, |i, _| v[i])
}

/// A vector as a Col.
pub fn col_from(xs: &[f64]) -> Col<f64> {
    Col::from_fn(xs.len(), |i| xs[i])
}

/// An n x 1 Mat as a Col.
pub fn col_of(m: &Mat<f64>) -> Col<f64> {
    assert_eq!(m.ncols(), 1);
    Col::from_fn(m.nrows(), |i| m[(i, 0)])
}

/// A Col as an n x 1 Mat.
pub fn col_mat(c: &Col<f64>) -> Mat<f64> {
    Mat::from_fn(c.nrows(), 1, |i, _| c[i])
}

/// A Col as a 1 x n Mat.
pub fn row_mat(c: &Col<f64>) -> Mat<f64> {
    Mat::from_fn(1, c.nrows(), |_, j| c[j])
}

/// A number as a 1 x 1 Mat.
pub fn scalar_mat(x: f64) -> Mat<f64> {
    Mat::from_fn(1, 1, |_, _| x)
}

/// A Mat from its rows.
pub fn mat_from_rows(rows: &[&[f64]]) -> Mat<f64> {
    Mat::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

/// `0.5 (X + Xᵀ)` of a square matrix.
pub fn symmetrise(x: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(x.nrows(), x.ncols(), |i, j| 0.5 * (x[(i, j)] + x[(j, i)]))
}

/// Symmetrise the columns of a Jacobian w.r.t. a d x d matrix: 0.5 (d(:,ab) + d(:,ba)).
pub fn sym_cols(m: &Mat<f64>, d: usize) -> Mat<f64> {
    assert_eq!(m.ncols(), d * d);
    let mut out = m.clone();
    pilco::linalg::symmetrise_cov_columns(&mut out, d);
    out
}

pub mod finite_diff;
pub mod monte_carlo;
pub mod random;
