//! What an ensemble of two verifiers (`eval --ensemble`) does with its members' choices: on the
//! evaluation seeds, each step samples `k` candidates at temperature 1, executes the one with
//! the highest mean score, and counts how often the two members' own top candidates agree and
//! whether the ensemble's is one of them. Each pick's distance from the scripted expert's
//! action (the label's `normalised_rmse` over the default `--label-dims`) is averaged too,
//! against a random candidate's.
//! `cargo run --release --example ensemble_agreement -- POLICY VERIFIER_A VERIFIER_B K EPISODES`.

use rand::{Rng, SeedableRng};
use verispace_cli::bench::sim::EVAL_FIRST_SEED;
use verispace_cli::eval::mean_scores;
use verispace_cli::train::normalised_rmse;
use verispace_common::selection::{Selection, Selector};
use verispace_common::Action;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};
use verispace_verifier::model::checkpoint;

/// The candidate the eval's argmax takes from `scores` (equal scores go to the lower index).
fn top(candidates: &[Action], scores: &[f32]) -> usize {
    let scores: Vec<Option<f32>> = scores.iter().copied().map(Some).collect();
    Selector::new(Selection::Argmax, None)
        .expect("argmax needs nothing")
        .select(candidates, &scores)
        .expect("k >= 1")
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() == 6,
        "usage: ensemble_agreement POLICY VERIFIER_A VERIFIER_B K EPISODES"
    );
    let device = candle_core::Device::Cpu;
    let policy = verispace_nn::policy::load_checkpoint(std::path::Path::new(&args[1]), &device)?;
    let a = checkpoint::load(std::path::Path::new(&args[2]), &device)?;
    let b = checkpoint::load(std::path::Path::new(&args[3]), &device)?;
    let k: usize = args[4].parse()?;
    let episodes: u64 = args[5].parse()?;
    let stats = policy.action_tokenizer().stats().clone();
    let label_dims = verispace_cli::train::DEFAULT_LABEL_DIMS;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let (mut steps, mut agree, mut picks_a, mut picks_b, mut neither, mut successes) =
        (0usize, 0usize, 0usize, 0usize, 0usize, 0usize);
    // Summed labels of A's, B's, the ensemble's and a random candidate's picks.
    let mut labels = [0f64; 4];
    for task in Task::ALL {
        for seed in EVAL_FIRST_SEED..EVAL_FIRST_SEED + episodes {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            while !ep.done() {
                let frame = ep.render();
                let observation = ep.observation("agreement", &frame, 0);
                let input =
                    policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                let candidates = policy.sample(&input, k, 1.0, &mut rng)?;
                let scores_a = mean_scores(&[&a], &observation, &candidates)?;
                let scores_b = mean_scores(&[&b], &observation, &candidates)?;
                // The ensemble's mean, as `mean_scores(&[&a, &b], ..)` computes it, without
                // scoring every candidate twice more.
                let mean: Vec<f32> = scores_a
                    .iter()
                    .zip(&scores_b)
                    .map(|(x, y)| (x + y) / 2.0)
                    .collect();
                let (top_a, top_b) = (top(&candidates, &scores_a), top(&candidates, &scores_b));
                let chosen = top(&candidates, &mean);
                let expert = expert::act(ep.world());
                let label =
                    |i: usize| normalised_rmse(&candidates[i], &expert, &stats, &label_dims);
                let random = rng.random_range(0..candidates.len());
                for (sum, i) in labels.iter_mut().zip([top_a, top_b, chosen, random]) {
                    *sum += label(i) as f64;
                }
                steps += 1;
                agree += (top_a == top_b) as usize;
                picks_a += (chosen == top_a) as usize;
                picks_b += (chosen == top_b) as usize;
                neither += (chosen != top_a && chosen != top_b) as usize;
                ep.step(&candidates[chosen]);
            }
            successes += ep.success() as usize;
        }
    }
    let share = |n: usize| 100.0 * n as f64 / steps as f64;
    let mean = |sum: f64| sum / steps as f64;
    println!(
        "{steps} steps of {} episodes, {successes} successes",
        4 * episodes
    );
    println!(
        "members agree: {:.1} %; the ensemble takes A's top: {:.1} %, B's: {:.1} %, neither: {:.1} %",
        share(agree),
        share(picks_a),
        share(picks_b),
        share(neither)
    );
    println!(
        "mean label: A's top {:.3}, B's top {:.3}, the ensemble's {:.3}, a random candidate's {:.3}",
        mean(labels[0]),
        mean(labels[1]),
        mean(labels[2]),
        mean(labels[3])
    );
    Ok(())
}
