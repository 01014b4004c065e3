//! What choosing among the base policy's samples gains with rules other than the verifier's
//! argmax: on the evaluation seeds, each step samples `k` candidates at temperature `tau` and
//! executes the one a rule picks, then reports the success per task. Distances are the one
//! `verispace train` labels its preference pairs with (`normalised_rmse` over its default
//! `--label-dims`). Rules without a verifier:
//! - `first`: the first sample, unranked (what one sample at `tau` gives);
//! - `nearest-previous`: the sample nearest the action executed at the step before, so that the
//!   motion stays as consistent from step to step as the samples allow (the first step takes
//!   the first sample);
//! - `medoid`: the sample with the least summed distance to the others, the samples' consensus
//!   (`verispace eval`'s `medoid` method);
//! - `smallest-motion`: the sample with the shortest translation;
//! - `oracle`: the sample nearest the scripted expert's action, a perfect verifier by the
//!   labels' distance: the ceiling any verifier has with the policy's samples.
//!
//! Rules that need a `VERIFIER` checkpoint:
//! - `verifier`: the highest score, as the fabric's `argmax` selection;
//! - `verifier-central`: the highest score among the `ceil(k / 2)` samples nearest the
//!   consensus (least summed distance to the others), so that the verifier chooses only among
//!   samples the policy agrees on;
//! - `verifier-consensus`: the `consensus` selection rule, the score and the samples'
//!   agreement weighed equally, as the coordinator applies it.
//!
//! At the end it also says how central the rule's choices were: the share of steps at which
//! the choice was the medoid, and the choice's mean rank by its summed distance to the others
//! (0 for the medoid, about `(k - 1) / 2` for a random sample).
//!
//! `cargo run --release --example selection_rules -- POLICY RULE K TAU EPISODES [VERIFIER]`.

use rand::SeedableRng;
use verispace_cli::bench::sim::EVAL_FIRST_SEED;
use verispace_cli::eval::selector;
use verispace_common::selection::Selection;
use verispace_common::Action;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

const RULES: [&str; 8] = [
    "first",
    "nearest-previous",
    "medoid",
    "smallest-motion",
    "oracle",
    "verifier",
    "verifier-central",
    "verifier-consensus",
];

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() == 6 || args.len() == 7,
        "usage: selection_rules POLICY RULE K TAU EPISODES [VERIFIER]"
    );
    let device = candle_core::Device::Cpu;
    let policy = verispace_nn::policy::load_checkpoint(std::path::Path::new(&args[1]), &device)?;
    let rule = args[2].as_str();
    anyhow::ensure!(
        RULES.contains(&rule),
        "RULE is one of {RULES:?}, not {rule}"
    );
    let k: usize = args[3].parse()?;
    let tau: f32 = args[4].parse()?;
    let episodes: u64 = args[5].parse()?;
    let verifier = match args.get(6) {
        Some(path) => Some(verispace_verifier::model::checkpoint::load(
            std::path::Path::new(path),
            &device,
        )?),
        None => None,
    };
    anyhow::ensure!(
        verifier.is_some() == rule.starts_with("verifier"),
        "the rules verifier, verifier-central and verifier-consensus need a VERIFIER, and only \
         they read one"
    );
    let stats = policy.action_tokenizer().stats().clone();
    let consensus = selector(Selection::Consensus, &stats);
    let distance = |a: &Action, b: &Action| consensus.distance(a, b);
    let translation = |a: &Action| a.0[..3].iter().map(|x| x * x).sum::<f32>();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut total = 0;
    // Over all steps: how many chose a candidate no other was nearer the consensus than, and
    // the sum of the choices' ranks by their distance to the others.
    let (mut steps, mut central, mut rank_sum) = (0usize, 0usize, 0usize);
    for task in Task::ALL {
        let mut successes = 0;
        for seed in EVAL_FIRST_SEED..EVAL_FIRST_SEED + episodes {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            let mut previous: Option<Action> = None;
            let mut step = 0u64;
            while !ep.done() {
                let frame = ep.render();
                let input =
                    policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                let candidates = policy.sample(&input, k, tau, &mut rng)?;
                let spread = consensus.distances_to_others(&candidates);
                let least = |cost: &[f32]| {
                    (0..cost.len())
                        .min_by(|&a, &b| cost[a].total_cmp(&cost[b]))
                        .expect("k >= 1")
                };
                let chosen = match (rule, previous, &verifier) {
                    ("nearest-previous", Some(p), _) => least(
                        &candidates
                            .iter()
                            .map(|a| distance(a, &p))
                            .collect::<Vec<_>>(),
                    ),
                    // The spread is `eval::medoid`'s, and `least` breaks ties the same way.
                    ("medoid", _, _) => least(&spread),
                    ("smallest-motion", _, _) => {
                        least(&candidates.iter().map(translation).collect::<Vec<_>>())
                    }
                    ("oracle", _, _) => {
                        let e = expert::act(ep.world());
                        least(
                            &candidates
                                .iter()
                                .map(|a| distance(a, &e))
                                .collect::<Vec<_>>(),
                        )
                    }
                    (_, _, Some(verifier)) => {
                        let observation = ep.observation("selection", &frame, step);
                        let prefix = verifier.encode_prefix(&observation)?;
                        let scores = verifier.score(&prefix, &candidates)?.scores;
                        if rule == "verifier-consensus" {
                            let scores: Vec<Option<f32>> = scores.into_iter().map(Some).collect();
                            consensus.select(&candidates, &scores).expect("k >= 1")
                        } else {
                            let mut eligible: Vec<usize> = (0..k).collect();
                            if rule == "verifier-central" {
                                eligible.sort_by(|&a, &b| spread[a].total_cmp(&spread[b]));
                                eligible.truncate(k.div_ceil(2));
                            }
                            eligible
                                .into_iter()
                                .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
                                .expect("k >= 1")
                        }
                    }
                    _ => 0,
                };
                let rank = spread.iter().filter(|&&d| d < spread[chosen]).count();
                steps += 1;
                central += (rank == 0) as usize;
                rank_sum += rank;
                ep.step(&candidates[chosen]);
                previous = Some(candidates[chosen]);
                step += 1;
            }
            successes += ep.success() as usize;
        }
        total += successes;
        println!("{}: {successes}/{episodes}", task.slug());
    }
    println!("all: {total}/{}", 4 * episodes);
    let steps_f = steps.max(1) as f64;
    println!(
        "the choice is the medoid at {:.1} % of {steps} steps; its mean rank by distance to the others {:.2} (a random sample's {:.2})",
        100.0 * central as f64 / steps_f,
        rank_sum as f64 / steps_f,
        (k as f64 - 1.0) / 2.0
    );
    Ok(())
}
