//! A per-thread pool of small `Mat<f64>` and `Vec<f64>` buffers.
//!
//! The adjoint's tape (moment caches, controller tapes) holds a few
//! thousand small matrices per `J + ∇J` at valve scale; they are dropped
//! at the end of one evaluation and allocated again, with the same shapes,
//! in the next. faer's matrices are aligned allocations, which bypass the
//! allocator's per-thread cache, so this churn was ≈ 15 % of the valve
//! profile. Buffers given back here are handed out again for the same
//! shape (same stride, so the same kernels run on them), zeroed or
//! overwritten: results are bit for bit those of fresh allocations.

use std::cell::RefCell;

use faer::{Mat, MatRef};

/// Buffers with more elements than this are not kept.
const MAX_ELEMS: usize = 1 << 10;
/// At most this many buffers of one shape are kept.
const MAX_PER_SHAPE: usize = 1024;
/// At most this many shapes are kept (per kind).
const MAX_SHAPES: usize = 64;

/// The kept matrices of one shape `(nrows, ncols)`.
type MatSlot = ((usize, usize), Vec<Mat<f64>>);

#[derive(Default)]
struct Pool {
    mats: Vec<MatSlot>,
    vecs: Vec<(usize, Vec<Vec<f64>>)>,
}

thread_local! {
    static POOL: RefCell<Pool> = RefCell::new(Pool::default());
}

fn pop_mat(nrows: usize, ncols: usize) -> Option<Mat<f64>> {
    if nrows == 0 || ncols == 0 {
        return None;
    }
    POOL.try_with(|p| {
        let mut p = p.try_borrow_mut().ok()?;
        let slot = p.mats.iter_mut().find(|(k, _)| *k == (nrows, ncols))?;
        slot.1.pop()
    })
    .ok()
    .flatten()
}

fn pop_vec(len: usize) -> Option<Vec<f64>> {
    if len == 0 {
        return None;
    }
    POOL.try_with(|p| {
        let mut p = p.try_borrow_mut().ok()?;
        let slot = p.vecs.iter_mut().find(|(k, _)| *k == len)?;
        slot.1.pop()
    })
    .ok()
    .flatten()
}

/// A zero `nrows x ncols` matrix, as `Mat::zeros`.
pub(crate) fn zeros(nrows: usize, ncols: usize) -> Mat<f64> {
    match pop_mat(nrows, ncols) {
        Some(mut m) => {
            m.fill(0.0);
            m
        }
        None => Mat::zeros(nrows, ncols),
    }
}

/// A copy of `src`, as `src.to_owned()`.
pub(crate) fn copy(src: MatRef<'_, f64>) -> Mat<f64> {
    match pop_mat(src.nrows(), src.ncols()) {
        Some(mut m) => {
            m.copy_from(src);
            m
        }
        None => src.to_owned(),
    }
}

/// As `Mat::from_fn` (`f` is called once per entry).
pub(crate) fn from_fn(
    nrows: usize,
    ncols: usize,
    mut f: impl FnMut(usize, usize) -> f64,
) -> Mat<f64> {
    match pop_mat(nrows, ncols) {
        Some(mut m) => {
            for j in 0..ncols {
                for i in 0..nrows {
                    m[(i, j)] = f(i, j);
                }
            }
            m
        }
        None => Mat::from_fn(nrows, ncols, f),
    }
}

/// A zero vector of length `len`, as `vec![0.0; len]`.
pub(crate) fn vec_zeros(len: usize) -> Vec<f64> {
    match pop_vec(len) {
        Some(mut v) => {
            v.fill(0.0);
            v
        }
        None => vec![0.0; len],
    }
}

/// A copy of `src`, as `src.to_vec()`.
pub(crate) fn vec_copy(src: &[f64]) -> Vec<f64> {
    match pop_vec(src.len()) {
        Some(mut v) => {
            v.copy_from_slice(src);
            v
        }
        None => src.to_vec(),
    }
}

/// Keep `m` for a later request of its shape.
pub(crate) fn put(m: Mat<f64>) {
    let key = (m.nrows(), m.ncols());
    if key.0 == 0 || key.1 == 0 || key.0 * key.1 > MAX_ELEMS {
        return;
    }
    let _ = POOL.try_with(|p| {
        if let Ok(mut p) = p.try_borrow_mut() {
            keep(&mut p.mats, key, m);
        }
    });
}

/// Keep `v` for a later request of its length.
pub(crate) fn put_vec(v: Vec<f64>) {
    let len = v.len();
    if len == 0 || len > MAX_ELEMS {
        return;
    }
    let _ = POOL.try_with(|p| {
        if let Ok(mut p) = p.try_borrow_mut() {
            keep(&mut p.vecs, len, v);
        }
    });
}

/// Files `item` under `key` in `slots`, within the pool's bounds
/// (at most [`MAX_SHAPES`] keys, [`MAX_PER_SHAPE`] items per key).
fn keep<K: PartialEq, T>(slots: &mut Vec<(K, Vec<T>)>, key: K, item: T) {
    if let Some(slot) = slots.iter_mut().find(|(k, _)| *k == key) {
        if slot.1.len() < MAX_PER_SHAPE {
            slot.1.push(item);
        }
    } else if slots.len() < MAX_SHAPES {
        slots.push((key, vec![item]));
    }
}
