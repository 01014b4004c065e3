//! `verispace train-policy`: behaviour cloning of the base policy on expert demonstrations.
//!
//! Every step of every training demonstration is one sample: its RGB frame, its instruction
//! and the expert's action as seven action tokens. The loss is the tokens' cross-entropy
//! (teacher forcing), the optimiser AdamW with a linear warm-up to a constant learning rate.
//! The last `val_demos` demonstrations of each file are held out and scored at every
//! checkpoint. A checkpoint is the policy's checkpoint directory plus `train_state.json`;
//! `--resume` continues from it with the weights, the step count and the sampling stream
//! restored (AdamW's moment estimates start afresh).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::Device;
use candle_nn::{Optimizer, VarMap};
use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use verispace_common::action::ACTION_DIM;
use verispace_common::Action;
use verispace_dataset::{dataset_files, Demo, Reader};
use verispace_nn::action_tokenizer::ActionStats;
use verispace_nn::policy::{self, BasePolicy, PolicyConfig, PolicyInput};
use verispace_nn::text::TextTokenizer;

/// How to train (the `verispace train-policy` flags).
#[derive(Clone, Debug, Serialize, Deserialize, clap::Args)]
pub struct TrainPolicyOptions {
    /// An HDF5 file or a directory of them (what `verispace collect` wrote).
    #[arg(long, default_value = "data/sim")]
    pub data: PathBuf,
    /// The checkpoint directory to write (and to resume from).
    #[arg(long, default_value = "models/policy")]
    pub out: PathBuf,
    /// The text tokenizer (its last 256 ids are the action tokens).
    #[arg(long, default_value = "models/tiny/tokenizer.json")]
    pub tokenizer: PathBuf,
    /// Optimiser steps in all (a resumed run counts the steps already done).
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    /// Samples per step.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Learning rate after the warm-up.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Linear warm-up steps.
    #[arg(long, default_value_t = 100)]
    pub warmup: usize,
    /// AdamW's decoupled weight decay.
    #[arg(long, default_value_t = 0.01)]
    pub weight_decay: f64,
    /// Steps between checkpoints (and validation).
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: usize,
    /// Demonstrations held out at the end of each file.
    #[arg(long, default_value_t = 5)]
    pub val_demos: usize,
    /// Seed of the batch sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the checkpoint in `--out`.
    #[arg(long)]
    pub resume: bool,
    /// Show a progress bar on stderr.
    #[arg(skip = true)]
    #[serde(skip)]
    pub progress: bool,
}

/// What training measured.
#[derive(Clone, Debug, Serialize)]
pub struct TrainPolicyReport {
    pub steps: usize,
    pub train_samples: usize,
    pub val_samples: usize,
    /// Mean over the last 50 steps.
    pub train_loss: f32,
    pub train_token_accuracy: f32,
    pub val_loss: f32,
    pub val_token_accuracy: f32,
    pub seconds: f64,
}

/// The trainer's own state, next to the checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainState {
    step: usize,
    options: TrainPolicyOptions,
}

struct Sample {
    demo: usize,
    t: usize,
    tokens: [u32; ACTION_DIM],
}

/// Loaded demonstrations split into training and validation.
struct Data {
    demos: Vec<Demo>,
    train: Vec<Sample>,
    val: Vec<Sample>,
}

fn load(options: &TrainPolicyOptions) -> anyhow::Result<(Vec<Demo>, Vec<bool>)> {
    let mut demos = Vec::new();
    let mut held_out = Vec::new();
    let files = dataset_files(&options.data)?;
    anyhow::ensure!(
        !files.is_empty(),
        "no *.hdf5 files in {}",
        options.data.display()
    );
    for file in files {
        let reader = Reader::open(&file)?;
        let names = reader.demo_names();
        anyhow::ensure!(
            names.len() > options.val_demos,
            "{} has {} demonstrations; holding out {} leaves none to train on",
            file.display(),
            names.len(),
            options.val_demos
        );
        for (i, name) in names.iter().enumerate() {
            demos.push(reader.read(name)?);
            held_out.push(i >= names.len() - options.val_demos);
        }
    }
    Ok((demos, held_out))
}

/// Per-dimension 1st and 99th percentiles of the training actions, OpenVLA's normalisation.
/// A dimension the expert never varies (roll and pitch stay level) gets a small symmetric
/// range, since the tokenizer needs q01 < q99.
pub fn action_stats<'a>(actions: impl Iterator<Item = &'a [f32; ACTION_DIM]>) -> ActionStats {
    let actions: Vec<&[f32; ACTION_DIM]> = actions.collect();
    let mut q01 = [0.0; ACTION_DIM];
    let mut q99 = [0.0; ACTION_DIM];
    for d in 0..ACTION_DIM {
        let mut v: Vec<f32> = actions.iter().map(|a| a[d]).collect();
        v.sort_by(f32::total_cmp);
        let at = |q: f32| v[((v.len() - 1) as f32 * q).round() as usize];
        let (lo, hi) = (at(0.01), at(0.99));
        let (lo, hi) = if hi - lo < 1e-3 {
            let mid = (lo + hi) / 2.0;
            (mid - 0.01, mid + 0.01)
        } else {
            (lo, hi)
        };
        q01[d] = lo;
        q99[d] = hi;
    }
    let mut mask = [true; ACTION_DIM];
    mask[ACTION_DIM - 1] = false;
    ActionStats { q01, q99, mask }
}

fn inputs(policy: &BasePolicy, data: &Data, batch: &[&Sample]) -> anyhow::Result<Vec<PolicyInput>> {
    batch
        .iter()
        .map(|s| {
            let demo = &data.demos[s.demo];
            Ok(policy.input(
                demo.frame_rgb(s.t),
                demo.width,
                demo.height,
                &demo.instruction,
            )?)
        })
        .collect()
}

fn evaluate(policy: &BasePolicy, data: &Data, batch: usize) -> anyhow::Result<(f32, f32)> {
    let (mut loss, mut acc, mut n) = (0.0, 0.0, 0usize);
    for chunk in data.val.chunks(batch) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let ins = inputs(policy, data, &refs)?;
        let targets: Vec<_> = chunk.iter().map(|s| s.tokens).collect();
        let (l, a) = policy.loss(&ins.iter().collect::<Vec<_>>(), &targets)?;
        loss += l.to_scalar::<f32>()? * chunk.len() as f32;
        acc += a * chunk.len() as f32;
        n += chunk.len();
    }
    Ok((loss / n.max(1) as f32, acc / n.max(1) as f32))
}

/// Trains (or resumes training) and writes the checkpoint to `options.out`.
pub fn train_policy(options: &TrainPolicyOptions) -> anyhow::Result<TrainPolicyReport> {
    let started = Instant::now();
    let device = Device::Cpu;
    let state_path = options.out.join("train_state.json");
    let resume_from = if options.resume && state_path.exists() {
        let state: TrainState = serde_json::from_str(&std::fs::read_to_string(&state_path)?)
            .with_context(|| format!("reading {}", state_path.display()))?;
        Some(state.step)
    } else {
        None
    };

    let (demos, held_out) = load(options)?;
    let text = TextTokenizer::from_file(&options.tokenizer, true)?;
    let cfg = match resume_from {
        Some(_) => policy::read_checkpoint_config(&options.out)?,
        None => PolicyConfig::tiny(
            text.vocab_size(),
            action_stats(
                demos
                    .iter()
                    .zip(&held_out)
                    .filter(|(_, h)| !**h)
                    .flat_map(|(d, _)| d.actions.iter()),
            ),
        ),
    };
    let (model, mut varmap) = policy::init(cfg.clone(), text.clone(), &device)?;
    if resume_from.is_some() {
        varmap
            .load(options.out.join("model.safetensors"))
            .with_context(|| format!("loading {}/model.safetensors", options.out.display()))?;
    }
    let mut train = Vec::new();
    let mut val = Vec::new();
    for (i, demo) in demos.iter().enumerate() {
        for (t, a) in demo.actions.iter().enumerate() {
            let sample = Sample {
                demo: i,
                t,
                tokens: model.action_tokenizer().encode(&Action(*a)),
            };
            if held_out[i] {
                val.push(sample)
            } else {
                train.push(sample)
            }
        }
    }
    let data = Data { demos, train, val };

    let first_step = resume_from.unwrap_or(0);
    let mut rng = StdRng::seed_from_u64(options.seed.wrapping_add(first_step as u64));
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: options.lr,
            weight_decay: options.weight_decay,
            ..Default::default()
        },
    )?;
    let bar = if options.progress {
        ProgressBar::new(options.steps as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps  {msg}  [{elapsed} < {eta}]")
            .expect("literal template"),
    );
    bar.set_position(first_step as u64);
    let mut recent: Vec<(f32, f32)> = Vec::new();
    let mut val_metrics = (f32::NAN, f32::NAN);
    let save = |step: usize, varmap: &VarMap| -> anyhow::Result<()> {
        policy::save_checkpoint(&options.out, &cfg, &text, varmap)?;
        let state = TrainState {
            step,
            options: options.clone(),
        };
        std::fs::write(&state_path, serde_json::to_string_pretty(&state)? + "\n")?;
        Ok(())
    };
    for step in first_step..options.steps {
        let lr = options.lr * ((step + 1) as f64 / options.warmup.max(1) as f64).min(1.0);
        opt.set_learning_rate(lr);
        let batch: Vec<&Sample> = (0..options.batch)
            .map(|_| &data.train[rng.random_range(0..data.train.len())])
            .collect();
        let ins = inputs(&model, &data, &batch)?;
        let targets: Vec<_> = batch.iter().map(|s| s.tokens).collect();
        let (loss, acc) = model.loss(&ins.iter().collect::<Vec<_>>(), &targets)?;
        opt.backward_step(&loss)?;
        recent.push((loss.to_scalar()?, acc));
        if recent.len() > 50 {
            recent.remove(0);
        }
        let (l, a) = mean(&recent);
        bar.set_message(format!(
            "loss {l:.3}  token acc {a:.3}  val acc {:.3}",
            val_metrics.1
        ));
        bar.inc(1);
        let done = step + 1 == options.steps;
        if (step + 1) % options.checkpoint_every.max(1) == 0 || done {
            val_metrics = evaluate(&model, &data, options.batch)?;
            save(step + 1, &varmap)?;
            tracing::info!(
                step = step + 1,
                loss = l,
                token_accuracy = a,
                val_loss = val_metrics.0,
                val_token_accuracy = val_metrics.1,
                "checkpoint"
            );
        }
    }
    if first_step >= options.steps {
        val_metrics = evaluate(&model, &data, options.batch)?;
    }
    bar.finish();
    let (train_loss, train_token_accuracy) = mean(&recent);
    Ok(TrainPolicyReport {
        steps: options.steps,
        train_samples: data.train.len(),
        val_samples: data.val.len(),
        train_loss,
        train_token_accuracy,
        val_loss: val_metrics.0,
        val_token_accuracy: val_metrics.1,
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn mean(xs: &[(f32, f32)]) -> (f32, f32) {
    let n = xs.len().max(1) as f32;
    (
        xs.iter().map(|x| x.0).sum::<f32>() / n,
        xs.iter().map(|x| x.1).sum::<f32>() / n,
    )
}
