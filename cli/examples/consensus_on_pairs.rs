//! How the samples' consensus ranks the training labels' own candidates: on the preference
//! data that `verispace train --data-cache DIR` stored, each timestep's candidates ranked by
//! their summed distance to the others (the `consensus` selection rule's distance, fewer is
//! better), and with a `VERIFIER` by its scores and by the `consensus` rule's blend of the two.
//! For the training and held-out timesteps it prints the pair accuracy (the share of preference
//! pairs ranked the label's way, ties counting half) and, with costed labels, how often the
//! top-ranked candidate is among the cheapest, against a random candidate's chance.
//!
//! `cargo run --release --example consensus_on_pairs -- POLICY DATA_CACHE_DIR [VERIFIER]`.

use std::io::BufReader;

use verispace_cli::eval::selector;
use verispace_cli::train::data_cache::{PreferenceData, EXAMPLES_FILE};
use verispace_cli::train::{ordered_share, Example};
use verispace_common::selection::{Selection, Selector};

/// Pair accuracy and the top candidate's share of the cheapest over `examples`, each ranked by
/// `rank` (higher is better).
struct Tally {
    right: f64,
    pairs: usize,
    cheapest: f64,
    with_costs: usize,
}

impl Tally {
    fn new() -> Tally {
        Tally {
            right: 0.0,
            pairs: 0,
            cheapest: 0.0,
            with_costs: 0,
        }
    }

    fn add(&mut self, e: &Example, rank: &[f32]) {
        self.right += f64::from(ordered_share(rank, &e.pairs)) * e.pairs.len() as f64;
        self.pairs += e.pairs.len();
        if let Some(costs) = &e.costs {
            let top = (0..rank.len())
                .max_by(|&a, &b| rank[a].total_cmp(&rank[b]).then(b.cmp(&a)))
                .expect("an example has candidates");
            let cost = |i: usize| costs[i].unwrap_or(usize::MAX);
            let least = (0..costs.len()).map(cost).min().expect("candidates");
            self.cheapest += f64::from(u8::from(cost(top) == least));
            self.with_costs += 1;
        }
    }

    fn line(&self, name: &str) -> String {
        let cheapest = if self.with_costs > 0 {
            format!(
                ", top among the cheapest {:.3}",
                self.cheapest / self.with_costs as f64
            )
        } else {
            String::new()
        };
        format!(
            "  {name}: pair accuracy {:.3} of {} pairs{cheapest}",
            self.right / self.pairs.max(1) as f64,
            self.pairs
        )
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() == 3 || args.len() == 4,
        "usage: consensus_on_pairs POLICY DATA_CACHE_DIR [VERIFIER]"
    );
    let device = candle_core::Device::Cpu;
    let policy = verispace_nn::policy::load_checkpoint(std::path::Path::new(&args[1]), &device)?;
    let consensus: Selector = selector(Selection::Consensus, policy.action_tokenizer().stats());
    let path = std::path::Path::new(&args[2]).join(EXAMPLES_FILE);
    let data: PreferenceData =
        bincode::deserialize_from(BufReader::new(std::fs::File::open(&path)?))?;
    let verifier = match args.get(3) {
        Some(dir) => Some(verispace_verifier::model::checkpoint::load(
            std::path::Path::new(dir),
            &device,
        )?),
        None => None,
    };
    for (name, examples) in [("training", &data.train), ("held-out", &data.val)] {
        let (mut central, mut scored, mut blended) = (Tally::new(), Tally::new(), Tally::new());
        let mut random_cheapest = 0.0;
        for e in examples.iter() {
            let spread = consensus.distances_to_others(&e.candidates);
            central.add(e, &spread.iter().map(|d| -d).collect::<Vec<_>>());
            if let Some(costs) = &e.costs {
                let cost = |c: &Option<usize>| c.unwrap_or(usize::MAX);
                let least = costs.iter().map(cost).min().expect("candidates");
                let n = costs.iter().filter(|c| cost(c) == least).count();
                random_cheapest += n as f64 / costs.len() as f64;
            }
            // Scoring the training timesteps too would take most of the run for little.
            if let (Some(verifier), "held-out") = (&verifier, name) {
                let prefix = verifier.encode_prefix(&e.observation)?;
                let scores = verifier.score(&prefix, &e.candidates)?.scores;
                scored.add(e, &scores);
                let some: Vec<Option<f32>> = scores.iter().copied().map(Some).collect();
                let blend: Vec<f32> = consensus
                    .consensus_scores(&e.candidates, &some)
                    .into_iter()
                    .map(|s| s.expect("every candidate is scored"))
                    .collect();
                blended.add(e, &blend);
            }
        }
        println!(
            "{name}: {} timesteps; a random candidate is among the cheapest {:.3}",
            examples.len(),
            random_cheapest / examples.len().max(1) as f64
        );
        println!("{}", central.line("consensus (least summed distance)"));
        if scored.pairs > 0 {
            println!("{}", scored.line("verifier"));
            println!(
                "{}",
                blended.line("consensus rule (verifier and consensus)")
            );
        }
    }
    Ok(())
}
