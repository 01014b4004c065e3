//! `verispace bench verifier`: prefix-shared scoring of `k` candidates with the tiny model on
//! the CPU. The weights are fresh (random); the cost of a forward pass does not depend on
//! their values. For each `k`: `prefix_ms` (scene and instruction, once), `shared_ms` (the
//! prefix plus all `k` candidates as one batch continuing it), `unshared_ms` (every candidate
//! scored with its own full sequence, scene included), medians over repeated runs.

use std::path::Path;
use std::time::Instant;

use candle_core::Device;
use serde::Serialize;
use verispace_common::Action;
use verispace_nn::action_tokenizer::ActionStats;
use verispace_verifier::model::{checkpoint, text::TextTokenizer, verispace::ModelConfig};

use super::fabric::bench_observation;

/// One row.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub k: usize,
    pub prefix_ms: f64,
    pub shared_ms: f64,
    pub unshared_ms: f64,
    pub threads: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Runs the benchmark for each of `ks` with `reps` repetitions (fewer for the unshared runs of
/// large `k`), calling `report` per row once all are measured.
pub fn run(
    tokenizer: &Path,
    ks: &[usize],
    reps: usize,
    mut report: impl FnMut(&Row),
) -> anyhow::Result<Vec<Row>> {
    let text = TextTokenizer::from_file(tokenizer, true)?;
    let stats = ActionStats {
        q01: [-0.03, -0.03, -0.03, -0.2, -0.2, -0.2, 0.0],
        q99: [0.03, 0.03, 0.03, 0.2, 0.2, 0.2, 1.0],
        mask: [true, true, true, true, true, true, false],
    };
    let cfg = ModelConfig::tiny(text.vocab_size());
    let (model, _weights) = checkpoint::init(cfg, text, stats, 0, &Device::Cpu)?;
    let obs = bench_observation(1);
    let candidates = |k: usize| -> Vec<Action> {
        (0..k)
            .map(|i| {
                Action([
                    0.001 * i as f32 - 0.01,
                    0.002,
                    -0.0005 * i as f32,
                    0.0,
                    0.003 * i as f32,
                    0.0,
                    (i % 2) as f32,
                ])
            })
            .collect()
    };
    // Warm-up: first-touch allocations and thread pools.
    let p = model.encode_prefix(&obs)?;
    model.score(&p, &candidates(8))?;
    // Repetitions are interleaved across k, so every row samples the same stretch of time and
    // a slow spell of the machine does not land on one row only.
    let mut prefix = vec![Vec::new(); ks.len()];
    let mut shared = vec![Vec::new(); ks.len()];
    let mut unshared = vec![Vec::new(); ks.len()];
    for rep in 0..reps.max(1) {
        for (i, &k) in ks.iter().enumerate() {
            let c = candidates(k);
            let t = Instant::now();
            let p = model.encode_prefix(&obs)?;
            prefix[i].push(ms(t));
            model.score(&p, &c)?;
            shared[i].push(ms(t));
            // Unshared runs cost k full passes; fewer of them for large k.
            if rep < (reps.max(1) * 4 / k.max(4)).max(1) {
                let t = Instant::now();
                model.score_unshared(&obs, &c)?;
                unshared[i].push(ms(t));
            }
        }
    }
    let round = |v: f64| (v * 100.0).round() / 100.0;
    let mut rows = Vec::new();
    for (i, &k) in ks.iter().enumerate() {
        let row = Row {
            k,
            prefix_ms: round(median(std::mem::take(&mut prefix[i]))),
            shared_ms: round(median(std::mem::take(&mut shared[i]))),
            unshared_ms: round(median(std::mem::take(&mut unshared[i]))),
            threads: candle_core::utils::get_num_threads(),
        };
        report(&row);
        rows.push(row);
    }
    Ok(rows)
}
