//! Wall time of one `train_sparse` at n = 2000, M = 300, D = 18, E = 9 on
//! the Robotino-like data of the benches, with the joint FITC refinement's
//! line-search budget from the command line (default: the options'):
//!
//!     cargo run --release -p pilco --example sparse_train_time -- 0 5
//!
//! (`cargo bench -p pilco --bench sparse -- sparse/train` is the criterion
//! measurement of the defaults.)

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use pilco::gp::sparse::train::{train_sparse, SparseTrainOptions};
use pilco::gp::MeanKind;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[path = "../benches/fixtures/mod.rs"]
mod fixtures;

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (x, y, _) = fixtures::robotino_data(2000, &mut rng);
    let budgets: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("a line-search count"))
        .collect();
    let budgets = if budgets.is_empty() {
        vec![SparseTrainOptions::default().line_searches]
    } else {
        budgets
    };
    for ls in budgets {
        for threads in [1, 2] {
            let opts = SparseTrainOptions {
                inducing: 300,
                line_searches: ls,
                threads,
                ..SparseTrainOptions::default()
            };
            let t = Instant::now();
            let (model, report) =
                train_sparse(x.clone(), y.clone(), MeanKind::Linear, &opts).unwrap();
            println!(
                "n = 2000, M = {}, line searches {ls}, threads {threads}: {:.2} s, FITC nlml {:.2}, {} evaluations ({})",
                model.support_len(),
                t.elapsed().as_secs_f64(),
                report.total_nlml(),
                report.outputs[0].evals,
                report.outputs[0].status
            );
        }
    }
}
