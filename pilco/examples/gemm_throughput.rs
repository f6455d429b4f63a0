//! Single-threaded double-precision matrix-product throughput of this
//! machine through faer (the library the hot loops call), for
//! `docs/performance.md`:
//!
//! ```text
//! cargo run --release -p pilco --example gemm_throughput
//! ```
//!
//! Square products of sizes 256, 512, 1024, and the shapes of the
//! Robotino-scale pair pass (200 x 18 by 18 x 200, 200 x 200 by 200 x 18).
//! Prints the best of several repetitions, in GFLOP/s (2 m n k flops).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;
use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};

fn rate(m: usize, k: usize, n: usize, reps: usize) -> f64 {
    let a = Mat::from_fn(m, k, |i, j| ((i * 31 + j * 17) % 13) as f64 * 0.1);
    let b = Mat::from_fn(k, n, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.1);
    let mut c = Mat::<f64>::zeros(m, n);
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        matmul(
            c.as_mut(),
            Accum::Replace,
            a.as_ref(),
            b.as_ref(),
            1.0,
            Par::Seq,
        );
        best = best.min(t.elapsed().as_secs_f64());
        black_box(&c);
    }
    2.0 * (m * n * k) as f64 / best / 1e9
}

fn main() {
    for s in [256, 512, 1024] {
        let reps = if s >= 1024 { 5 } else { 20 };
        println!("{s}x{s} by {s}x{s}: {:.1} GFLOP/s", rate(s, s, s, reps));
    }
    println!("200x18 by 18x200: {:.1} GFLOP/s", rate(200, 18, 200, 2000));
    println!("200x200 by 200x18: {:.1} GFLOP/s", rate(200, 200, 18, 2000));
    println!("75x3 by 3x75: {:.1} GFLOP/s", rate(75, 3, 75, 20000));
}
