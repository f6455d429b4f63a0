//! Prints `J` and `∇J` of the bench problems bit for bit (hex), to check
//! that a change leaves results identical:
//!
//! ```text
//! cargo run --release -p pilco --example gradient_bits > before.txt
//! ```

#![allow(clippy::unwrap_used, clippy::expect_used)]

use pilco::policy_search::GradientMode;

#[path = "../benches/fixtures/mod.rs"]
mod fixtures;

fn dump(name: &str, j: f64, g: &[f64]) {
    println!("{name} J {:016x} {j:.17e}", j.to_bits());
    for (q, v) in g.iter().enumerate() {
        println!("{name} g{q} {:016x} {v:.17e}", v.to_bits());
    }
}

fn main() {
    for mode in [GradientMode::Adjoint, GradientMode::Forward] {
        let (mut s, theta) = fixtures::valve();
        s.set_gradient_mode(mode);
        let (j, g) = s.value_and_grad(&theta).unwrap();
        dump(&format!("valve/{mode:?}"), j, &g);
        // A second evaluation on the same object (reused workspaces).
        let (j2, g2) = s.value_and_grad(&theta).unwrap();
        dump(&format!("valve2/{mode:?}"), j2, &g2);
    }
    let (mut s, theta) = fixtures::robotino(20);
    s.set_gradient_mode(GradientMode::Adjoint);
    let (j, g) = s.value_and_grad(&theta).unwrap();
    dump("robotino20/Adjoint", j, &g);
    let (j2, g2) = s.value_and_grad(&theta).unwrap();
    dump("robotino20b/Adjoint", j2, &g2);
}
