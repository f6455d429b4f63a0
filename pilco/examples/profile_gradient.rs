//! Repeated `J + ∇J` on a bench problem, for profilers (`perf record`,
//! `valgrind --tool=callgrind`):
//!
//! ```text
//! cargo run --release -p pilco --example profile_gradient -- robotino 20 5 adjoint
//! cargo run --release -p pilco --example profile_gradient -- valve 0 200 adjoint
//! ```
//!
//! Arguments: problem (`robotino` | `valve`), RBF centres (robotino only),
//! evaluations, mode (`adjoint` | `forward`), threads (default 1). Prints
//! the mean wall time per evaluation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use pilco::policy_search::GradientMode;

#[path = "../benches/fixtures/mod.rs"]
mod fixtures;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let problem = args.get(1).map_or("robotino", |s| s.as_str());
    let nc: usize = args.get(2).map_or(20, |s| s.parse().unwrap());
    let evals: usize = args.get(3).map_or(5, |s| s.parse().unwrap());
    let mode = match args.get(4).map_or("adjoint", |s| s.as_str()) {
        "forward" => GradientMode::Forward,
        _ => GradientMode::Adjoint,
    };
    let threads: usize = args.get(5).map_or(1, |s| s.parse().unwrap());
    let run = |f: &mut dyn FnMut() -> f64| {
        let mut j = f();
        let t = Instant::now();
        for _ in 0..evals {
            j = f();
        }
        let per = t.elapsed().as_secs_f64() / evals as f64;
        println!("{problem}: J = {j:.9}, {:.3} ms per J + ∇J", per * 1e3);
    };
    if problem == "valve" {
        let (mut s, theta) = fixtures::valve();
        s.set_gradient_mode(mode);
        s.set_threads(threads);
        run(&mut || s.value_and_grad(&theta).unwrap().0);
    } else {
        let (mut s, theta) = fixtures::robotino(nc);
        s.set_gradient_mode(mode);
        s.set_threads(threads);
        run(&mut || s.value_and_grad(&theta).unwrap().0);
    }
}
