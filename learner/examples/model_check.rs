//! How well a trained dynamics model predicts transitions it has not seen:
//! reads a run's rollouts.json, trains the GP on the first `k` rollouts
//! with each prior mean, and scores one-step predictions on the rest
//! (RMSE of the mean, mean predicted std, mean negative log predictive
//! density per output), printing the trained hyperparameters too.
//!
//! ```sh
//! cargo run --release -p learner --example model_check -- runs/<run>/rollouts.json 4
//! ```

use bus::RolloutMsg;
use learner::Dataset;
use pilco::gp::train::{train, TrainOptions};
use pilco::gp::MeanKind;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: model_check <rollouts.json> <k>")?;
    let k: usize = args.next().ok_or("k missing")?.parse()?;
    // Optional: noise floors per output, comma separated.
    let floor: Vec<f64> = match args.next() {
        Some(f) if !f.is_empty() => f.split(',').map(str::parse).collect::<Result<_, _>>()?,
        _ => Vec::new(),
    };
    let prior: Option<f64> = args.next().map(|s| s.parse()).transpose()?;
    let rollouts: Vec<RolloutMsg> = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    let d = rollouts[0].states[0].len();
    let a = rollouts[0].actions_applied[0].len();
    let mut train_set = Dataset::new(d, a);
    let mut test_set = Dataset::new(d, a);
    for (i, r) in rollouts.iter().enumerate() {
        if i < k {
            train_set.add_rollout(r)?;
        } else {
            test_set.add_rollout(r)?;
        }
    }
    let (x, y) = train_set.matrices();
    let (xt, yt) = test_set.matrices();
    println!("train {} test {}", x.nrows(), xt.nrows());
    for mean in [MeanKind::Identity, MeanKind::Linear] {
        let (model, report) = train(
            x.clone(),
            y.clone(),
            mean,
            &TrainOptions {
                noise_std_min: floor.clone(),
                mean_prior_scale: prior,
                ..TrainOptions::default()
            },
        )?;
        println!("== {mean}: nlml {:.1}", report.total_nlml());
        for e in 0..d {
            let h = &model.hypers()[e];
            let (mut se, mut sd, mut nlpd) = (0.0, 0.0, 0.0);
            let (mut se0, mut tot) = (0.0, 0.0);
            for i in 0..xt.nrows() {
                let row: Vec<f64> = (0..xt.ncols()).map(|j| xt[(i, j)]).collect();
                let (m, v) = model.predict(&row)?;
                let var = v[e] + h.noise_var();
                let r = yt[(i, e)] - m[e];
                se += r * r;
                sd += var.sqrt();
                nlpd += 0.5 * (r * r / var + var.ln() + (2.0 * std::f64::consts::PI).ln());
                let r0 = yt[(i, e)] - xt[(i, e)];
                se0 += r0 * r0;
                tot += 1.0;
            }
            let ls: Vec<String> = h
                .lengthscales_sq()
                .iter()
                .map(|l| format!("{:.2}", l.sqrt()))
                .collect();
            let own = h.mean_weights.get(e).copied().unwrap_or(f64::NAN);
            println!(
                "out {e}: rmse {:.4} (no-change {:.4}) std {:.4} nlpd {:7.2} | sf {:.4} sn {:.5} a_ee {:.3} |a|max-other {:.3} ls [{}]",
                (se / tot).sqrt(),
                (se0 / tot).sqrt(),
                sd / tot,
                nlpd / tot,
                h.signal_var().sqrt(),
                h.noise_var().sqrt(),
                own,
                h.mean_weights
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != e)
                    .map(|(_, w)| w.abs())
                    .fold(0.0, f64::max),
                ls.join(" ")
            );
        }
    }
    Ok(())
}
