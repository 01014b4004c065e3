//! `verispace train-policy`: behaviour cloning of the base policy on expert demonstrations.
//!
//! Every step of every training demonstration is one sample: its RGB frame, its instruction
//! and the expert's action as seven action tokens. The loss is the tokens' cross-entropy
//! (teacher forcing), the optimiser AdamW with a linear warm-up to a constant learning rate.
//! The last `val_demos` demonstrations of each file are held out and scored at every
//! checkpoint. A checkpoint is the policy's checkpoint directory plus `train_state.json`;
//! `--resume` continues from it with the weights, the step count and the sampling stream
//! restored. AdamW's moment estimates start afresh, so a resumed run warms its learning rate
//! up again: at full rate, the first updates with fresh moments move every weight by about
//! the learning rate whatever its gradient, a jolt that undoes part of what the checkpoint
//! had learnt.
//!
//! A real VLA starts from a vision tower pretrained on web images; ours starts from nothing, and
//! behaviour cloning alone teaches it to localise objects very slowly (the actions' gradient
//! reaches the patches only through the decoder's attention). So training adds a pointing
//! loss, the stand-in for that pretraining: channel `i` of the policy's keypoint layer is
//! trained, by a softmax over the patches, on where the privileged pose of object name `i` (or
//! of the gripper, or the gripper's shadow on the table) projects (spread bilinearly over the
//! nearest patch centres), and a linear
//! read-out of each patch's own grid position keeps "where" in the patch features too. A second
//! auxiliary loss teaches the decoder to read that geometry: from the hidden state at each of
//! the seven action positions, a linear head regresses the privileged quantities the expert
//! acts on, standardised per dimension (source minus gripper, target minus source, whether the
//! source is held, and the current phase's goal minus gripper). The read-out and state heads
//! are training-only: they are not part of the policy's checkpoint but are kept beside it, in
//! `train_heads.safetensors`, so that a resumed run goes on with them (a checkpoint without
//! that file starts them afresh). The policy still sees only RGB and the instruction.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Optimizer, VarMap};
use nalgebra::{Point3, Quaternion, UnitQuaternion};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use verispace_common::action::ACTION_DIM;
use verispace_common::Action;
use verispace_dataset::{dataset_files, Demo, Reader};
use verispace_nn::action_tokenizer::ActionStats;
use verispace_nn::policy::{self, BasePolicy, PolicyConfig, PolicyInput};
use verispace_nn::text::TextTokenizer;
use verispace_sim::render::{table_shadow, PinholeCamera};

use crate::progress::{bar, warmup_lr, RunningMeans};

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
    /// Steps at the end of the run over which the learning rate falls linearly to zero (0
    /// keeps it constant). At a constant rate the weights keep hopping from checkpoint to
    /// checkpoint (the policy's sign agreements swung by 10-30 points); annealing lets them
    /// settle.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub decay_steps: usize,
    /// AdamW's decoupled weight decay.
    #[arg(long, default_value_t = 0.01)]
    pub weight_decay: f64,
    /// Steps between checkpoints (and validation).
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: usize,
    /// Demonstrations held out at the end of each file.
    #[arg(long, default_value_t = 5)]
    pub val_demos: usize,
    /// Standard deviation, in bins, of the Gaussian soft labels of the action tokens (0 trains
    /// on one-hot labels).
    #[arg(long, default_value_t = 4.0)]
    pub label_sigma: f32,
    /// Weight of the pointing loss (0 turns it off).
    #[arg(long, default_value_t = 1.0)]
    pub pointing_weight: f64,
    /// Weight of the state-regression loss (0 turns it off).
    #[arg(long, default_value_t = 1.0)]
    pub state_weight: f64,
    /// Seed of the fresh weights and of the batch sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the checkpoint in `--out`.
    #[arg(long)]
    pub resume: bool,
    /// Decode the action tokens in parallel (`PolicyConfig::parallel_decoding`) rather than
    /// one after another. With `--resume` it switches a checkpoint that decodes them one after
    /// another, whose weights then fine-tune into it.
    #[arg(long)]
    #[serde(default)]
    pub parallel_decoding: bool,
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
    /// Fraction of objects (and grippers) whose patch the pointing head picks, last 50 steps.
    pub train_pointing_accuracy: f32,
    pub seconds: f64,
}

/// The training-only heads' weights (the state head and the patch-position read-out), next to
/// the checkpoint.
const TRAIN_HEADS_FILE: &str = "train_heads.safetensors";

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
    /// Where each visible object's (and the gripper's) centre lies on the patch grid.
    points: Vec<Point>,
    /// The privileged state the expert acts on ([`state_target`]), if the file has it.
    state: Option<[f32; STATE_DIM]>,
}

/// Values the state head regresses.
const STATE_DIM: usize = 14;

/// Source minus gripper and target minus source (decimetres, base frame), 1 when the source is
/// held, the goal of the current phase minus the gripper (the source before the grasp, the
/// target while it is held), and the source's yaw relative to the gripper's as the sine and
/// cosine of twice and four times the angle (the angle modulo the half and quarter turns under
/// which elongated and box-like objects look the same): what the expert's action is a function
/// of. The simulator's files list the source first and the target second; files without
/// privileged state give `None`.
fn state_target(demo: &Demo, t: usize) -> Option<[f32; STATE_DIM]> {
    let poses = demo.object_poses.as_ref()?;
    let ee = demo.ee_pos.as_ref()?[t];
    let ee_quat = demo.ee_quat.as_ref()?[t];
    let (src, tgt) = (poses[t].first()?, poses[t].get(1)?);
    let held = demo.held.as_ref().and_then(|h| h[t]) == Some(0);
    let mut out = [0.0; STATE_DIM];
    for d in 0..3 {
        out[d] = (src[d] - ee[d]) * 10.0;
        out[3 + d] = (tgt[d] - src[d]) * 10.0;
        let goal = if held { tgt[d] } else { src[d] };
        out[7 + d] = (goal - ee[d]) * 10.0;
    }
    out[6] = held as u8 as f32;
    let relative_yaw = yaw([src[3], src[4], src[5], src[6]]) - yaw(ee_quat);
    out[10] = (2.0 * relative_yaw).sin();
    out[11] = (2.0 * relative_yaw).cos();
    out[12] = (4.0 * relative_yaw).sin();
    out[13] = (4.0 * relative_yaw).cos();
    Some(out)
}

/// The yaw of the rotation `[qx, qy, qz, qw]` (the last of its roll-pitch-yaw angles), radians.
fn yaw([x, y, z, w]: [f32; 4]) -> f32 {
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
        .euler_angles()
        .2
}

/// The state head's mean squared error, from every action position of `context` (`[batch, 7,
/// hidden]`), over the batch's samples that have a state target. The targets are standardised
/// per dimension with `scale` (their standard deviations over the training samples), so that
/// the small offsets the approach depends on (source minus gripper, a few centimetres) weigh as
/// much as the large ones (target minus source). Also returns the error of each dimension.
fn state_loss(
    head: &candle_nn::Linear,
    context: &Tensor,
    batch: &[&Sample],
    scale: &[f32; STATE_DIM],
) -> anyhow::Result<(Tensor, Vec<f32>)> {
    let rows: Vec<u32> = (0..batch.len() as u32)
        .filter(|&i| batch[i as usize].state.is_some())
        .collect();
    let device = context.device();
    if rows.is_empty() {
        return Ok((Tensor::zeros((), DType::F32, device)?, Vec::new()));
    }
    let targets: Vec<f32> = rows
        .iter()
        .flat_map(|&i| {
            let state = batch[i as usize].state.expect("filtered");
            (0..STATE_DIM).map(move |d| state[d] / scale[d])
        })
        .collect();
    let targets = Tensor::from_vec(targets, (rows.len(), 1, STATE_DIM), device)?;
    let index = Tensor::from_vec(rows.clone(), rows.len(), device)?;
    let predicted = head.forward(&context.contiguous()?.index_select(&index, 0)?)?;
    let per_dim = predicted.broadcast_sub(&targets)?.sqr()?.mean((0, 1))?;
    Ok((per_dim.mean_all()?, per_dim.to_vec1()?))
}

/// Per-dimension standard deviations of the samples' state targets (1 where there are none
/// or a dimension does not vary).
fn state_scale(samples: &[Sample]) -> [f32; STATE_DIM] {
    let states: Vec<&[f32; STATE_DIM]> = samples.iter().filter_map(|s| s.state.as_ref()).collect();
    let n = states.len().max(1) as f32;
    let mut scale = [1.0; STATE_DIM];
    for (d, out) in scale.iter_mut().enumerate() {
        let mean = states.iter().map(|s| s[d]).sum::<f32>() / n;
        let var = states.iter().map(|s| (s[d] - mean).powi(2)).sum::<f32>() / n;
        if var > 1e-8 {
            *out = var.sqrt();
        }
    }
    scale
}

/// Name of the pointing head that finds the gripper; the other heads are the objects' names.
const GRIPPER_HEAD: &str = "gripper";
/// Name of the pointing head that finds the gripper's shadow on the table.
///
/// From one camera, a gripper high above and towards the camera projects where one low over
/// the source does (the viewing ray through the source runs at about 45 degrees); policies
/// without this head closed their fingers at such points, 5-8 cm from the source. The shadow
/// is what tells the two apart: it lies under the gripper, offset by its height along the
/// light's slant, so the gripper's and its shadow's image points together fix where the
/// gripper is over the table and how high.
const GRIPPER_SHADOW_HEAD: &str = "gripper shadow";

/// The pointing heads: one per object name in the demonstrations, then the gripper and its
/// shadow. Appending keeps the channels of checkpoints trained before the shadow head.
fn pointing_heads(demos: &[Demo]) -> Vec<String> {
    let mut names: Vec<String> = demos
        .iter()
        .flat_map(|d| d.object_names.iter().cloned())
        .collect();
    names.sort();
    names.dedup();
    names.push(GRIPPER_HEAD.to_string());
    names.push(GRIPPER_SHADOW_HEAD.to_string());
    names
}

/// Where an object's (or the gripper's) centre appears on the policy's patch grid.
struct Point {
    /// The pointing head, which is also the keypoint channel.
    head: usize,
    /// The patch the centre falls in.
    patch: usize,
    /// The pointing label: the centre's bilinear weights on the (up to four) patches whose
    /// centres surround it. A softmax trained on these has its expected coordinates at the
    /// point itself rather than at a patch centre, so the keypoint keeps sub-patch precision
    /// (a patch spans several centimetres of table; a grasp needs 1.5 cm).
    weights: Vec<(usize, f32)>,
}

/// Where step `t`'s objects and gripper appear on the policy's patch grid; points outside the
/// image, and demonstrations without privileged state or calibration, give none.
fn points(demo: &Demo, t: usize, heads: &[String], cfg: &PolicyConfig) -> Vec<Point> {
    let (Some(intrinsics), Some(extrinsics)) = (&demo.intrinsics, &demo.extrinsics) else {
        return Vec::new();
    };
    let camera =
        PinholeCamera::from_calibration(demo.width, demo.height, intrinsics[t], &extrinsics[t]);
    let grid = cfg.vision.grid();
    let point = |head: usize, p: [f32; 3]| {
        let (u, v, _) = camera.project(&Point3::from(p))?;
        // In patch units: patch (r, c) covers [c, c + 1) x [r, r + 1).
        let x = u / demo.width as f32 * grid as f32;
        let y = v / demo.height as f32 * grid as f32;
        let inside = (0.0..grid as f32).contains(&x) && (0.0..grid as f32).contains(&y);
        if !inside {
            return None;
        }
        let patch = y.floor() as usize * grid + x.floor() as usize;
        // Relative to the patch centres, clamped at the border.
        let last = (grid - 1) as f32;
        let (cx, cy) = ((x - 0.5).clamp(0.0, last), (y - 0.5).clamp(0.0, last));
        let (c0, r0) = (cx.floor() as usize, cy.floor() as usize);
        let (fx, fy) = (cx - c0 as f32, cy - r0 as f32);
        let (c1, r1) = ((c0 + 1).min(grid - 1), (r0 + 1).min(grid - 1));
        let mut weights: Vec<(usize, f32)> = Vec::with_capacity(4);
        for (r, c, w) in [
            (r0, c0, (1.0 - fx) * (1.0 - fy)),
            (r0, c1, fx * (1.0 - fy)),
            (r1, c0, (1.0 - fx) * fy),
            (r1, c1, fx * fy),
        ] {
            let p = r * grid + c;
            match weights.iter_mut().find(|(q, _)| *q == p) {
                Some((_, sum)) => *sum += w,
                None if w > 0.0 => weights.push((p, w)),
                None => {}
            }
        }
        Some(Point {
            head,
            patch,
            weights,
        })
    };
    let head = |name: &str| heads.iter().position(|h| h == name);
    let mut out = Vec::new();
    if let Some(poses) = &demo.object_poses {
        for (name, pose) in demo.object_names.iter().zip(&poses[t]) {
            if let Some(p) = head(name).and_then(|h| point(h, [pose[0], pose[1], pose[2]])) {
                out.push(p);
            }
        }
    }
    if let Some(ee) = &demo.ee_pos {
        let ee = Point3::from(ee[t]);
        let shadow = table_shadow(ee);
        for (name, p) in [(GRIPPER_HEAD, ee), (GRIPPER_SHADOW_HEAD, shadow)] {
            if let Some(p) = head(name).and_then(|h| point(h, p.into())) {
                out.push(p);
            }
        }
    }
    out
}

/// The mean squared error of a linear read-out of each patch's own grid position (row and
/// column scaled to -1..1) from its feature. Pointing alone only needs a patch to know what it
/// shows; the decoder also needs it to say where it is, since its 1-D rotary positions do not
/// carry the image's columns.
fn patch_position_loss(head: &candle_nn::Linear, patches: &Tensor) -> anyhow::Result<Tensor> {
    let (_, n, _) = patches.dims3()?;
    let grid = (n as f64).sqrt().round() as usize;
    let scale = |i: usize| 2.0 * i as f32 / (grid.max(2) - 1) as f32 - 1.0;
    let targets: Vec<f32> = (0..n)
        .flat_map(|p| [scale(p / grid), scale(p % grid)])
        .collect();
    let targets = Tensor::from_vec(targets, (1, n, 2), patches.device())?;
    let predicted = head.forward(patches)?;
    Ok(predicted.broadcast_sub(&targets)?.sqr()?.mean_all()?)
}

/// The pointing loss of a batch (the mean cross-entropy of each point's channel against its
/// bilinear label) and the fraction of points whose patch the channel ranks first.
/// `keypoint_logits` is the policy's `[batch, keypoints, patches]`; channel `i` is trained on
/// pointing head `i`, and channels past the heads stay free.
fn pointing_loss(keypoint_logits: &Tensor, batch: &[&Sample]) -> anyhow::Result<(Tensor, f32)> {
    let (b, n_heads, n_patches) = keypoint_logits.dims3()?;
    // One distribution over patches per channel.
    let log_p = candle_nn::ops::log_softmax(keypoint_logits, D::Minus1)?
        .reshape((b * n_heads, n_patches))?;
    let mut mask = vec![0f32; b * n_heads * n_patches];
    let mut n = 0usize;
    for (i, s) in batch.iter().enumerate() {
        for point in &s.points {
            for &(p, w) in &point.weights {
                mask[(i * n_heads + point.head) * n_patches + p] += w;
            }
            n += 1;
        }
    }
    let mask = Tensor::from_vec(mask, (b * n_heads, n_patches), keypoint_logits.device())?;
    let loss = ((&log_p * &mask)?.sum_all()? / -(n.max(1) as f64))?;
    let best: Vec<u32> = log_p.argmax(D::Minus1)?.to_vec1()?;
    let hits = batch
        .iter()
        .enumerate()
        .flat_map(|(i, s)| s.points.iter().map(move |p| (i, p.head, p.patch)))
        .filter(|&(i, h, p)| best[i * n_heads + h] as usize == p)
        .count();
    Ok((loss, hits as f32 / n.max(1) as f32))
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
            let mut demo = reader.read(name)?;
            // The policy sees only RGB; without depth, training holds less than half as much.
            demo.depth = None;
            demos.push(demo);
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

fn evaluate(
    policy: &BasePolicy,
    data: &Data,
    batch: usize,
    label_sigma: f32,
) -> anyhow::Result<(f32, f32)> {
    let (mut loss, mut acc, mut n) = (0.0, 0.0, 0usize);
    for chunk in data.val.chunks(batch) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let ins = inputs(policy, data, &refs)?;
        let targets: Vec<_> = chunk.iter().map(|s| s.tokens).collect();
        let out =
            policy.loss_with_features(&ins.iter().collect::<Vec<_>>(), &targets, label_sigma)?;
        loss += out.loss.to_scalar::<f32>()? * chunk.len() as f32;
        acc += out.token_accuracy * chunk.len() as f32;
        n += chunk.len();
    }
    Ok((loss / n.max(1) as f32, acc / n.max(1) as f32))
}

/// The learning rate of `step` in a run that started (or resumed) at `first_step`: the
/// warm-up from `first_step`, then constant, then the final linear decay.
fn scheduled_lr(options: &TrainPolicyOptions, first_step: usize, step: usize) -> f64 {
    let lr = warmup_lr(options.lr, options.warmup, step - first_step);
    let decay_start = options.steps.saturating_sub(options.decay_steps);
    if options.decay_steps == 0 || step < decay_start {
        return lr;
    }
    lr * (options.steps - step) as f64 / options.decay_steps as f64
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
    let mut cfg = match resume_from {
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
    if options.parallel_decoding {
        cfg.parallel_decoding = true;
    }
    let (model, mut varmap) = policy::init(cfg.clone(), text.clone(), options.seed, &device)?;
    if resume_from.is_some() {
        varmap
            .load(options.out.join("model.safetensors"))
            .with_context(|| format!("loading {}/model.safetensors", options.out.display()))?;
    }
    let heads = pointing_heads(&demos);
    anyhow::ensure!(
        heads.len() <= cfg.keypoints,
        "the demonstrations name {} objects, with the gripper and its shadow {} in all, but the \
         policy has {} keypoint channels to point at them with",
        heads.len() - 2,
        heads.len(),
        cfg.keypoints
    );
    let mut aux_vars = VarMap::new();
    let aux = verispace_nn::seeded::var_builder(&aux_vars, options.seed, DType::F32, &device);
    let state_head = candle_nn::linear(cfg.decoder.hidden_size, STATE_DIM, aux.pp("state"))?;
    let position_head = candle_nn::linear(cfg.vision.hidden_size, 2, aux.pp("position"))?;
    let heads_path = options.out.join(TRAIN_HEADS_FILE);
    if resume_from.is_some() && heads_path.exists() {
        aux_vars
            .load(&heads_path)
            .with_context(|| format!("loading {}", heads_path.display()))?;
    }
    let mut train = Vec::new();
    let mut val = Vec::new();
    for (i, demo) in demos.iter().enumerate() {
        for (t, a) in demo.actions.iter().enumerate() {
            let sample = Sample {
                demo: i,
                t,
                tokens: model.action_tokenizer().encode(&Action(*a)),
                points: points(demo, t, &heads, &cfg),
                state: state_target(demo, t),
            };
            if held_out[i] {
                val.push(sample)
            } else {
                train.push(sample)
            }
        }
    }
    let scale = state_scale(&train);
    let data = Data { demos, train, val };

    let first_step = resume_from.unwrap_or(0);
    let mut rng = StdRng::seed_from_u64(options.seed.wrapping_add(first_step as u64));
    let mut vars = varmap.all_vars();
    vars.extend(aux_vars.all_vars());
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: options.lr,
            weight_decay: options.weight_decay,
            ..Default::default()
        },
    )?;
    let bar = bar(options.steps, options.progress, "steps");
    bar.set_position(first_step as u64);
    let mut recent = RunningMeans::<3>::default();
    let mut val_metrics = (f32::NAN, f32::NAN);
    let save = |step: usize, varmap: &VarMap, aux_vars: &VarMap| -> anyhow::Result<()> {
        policy::save_checkpoint(&options.out, &cfg, &text, varmap)?;
        aux_vars.save(&heads_path)?;
        let state = TrainState {
            step,
            options: options.clone(),
        };
        std::fs::write(&state_path, serde_json::to_string_pretty(&state)? + "\n")?;
        Ok(())
    };
    for step in first_step..options.steps {
        opt.set_learning_rate(scheduled_lr(options, first_step, step));
        let batch: Vec<&Sample> = (0..options.batch)
            .map(|_| &data.train[rng.random_range(0..data.train.len())])
            .collect();
        let ins = inputs(&model, &data, &batch)?;
        let targets: Vec<_> = batch.iter().map(|s| s.tokens).collect();
        let out = model.loss_with_features(
            &ins.iter().collect::<Vec<_>>(),
            &targets,
            options.label_sigma,
        )?;
        let (pointing, pointing_acc) = pointing_loss(&out.keypoint_logits, &batch)?;
        let pointing = (pointing + patch_position_loss(&position_head, &out.patches)?)?;
        let (state, state_per_dim) = state_loss(&state_head, &out.action_context, &batch, &scale)?;
        recent.push([out.loss.to_scalar()?, out.token_accuracy, pointing_acc]);
        let state_value: f32 = state.to_scalar()?;
        let total = ((out.loss + (pointing * options.pointing_weight)?)?
            + (state * options.state_weight)?)?;
        opt.backward_step(&total)?;
        let [l, a, pa] = recent.mean();
        bar.set_message(format!(
            "loss {l:.3}  token acc {a:.3}  pointing acc {pa:.2}  val acc {:.3}",
            val_metrics.1
        ));
        bar.inc(1);
        let done = step + 1 == options.steps;
        if (step + 1) % options.checkpoint_every.max(1) == 0 || done {
            val_metrics = evaluate(&model, &data, options.batch, options.label_sigma)?;
            save(step + 1, &varmap, &aux_vars)?;
            tracing::info!(
                step = step + 1,
                loss = l,
                token_accuracy = a,
                pointing_accuracy = pa,
                state_mse = state_value,
                state_mse_per_dim = ?state_per_dim,
                val_loss = val_metrics.0,
                val_token_accuracy = val_metrics.1,
                "checkpoint"
            );
        }
    }
    if first_step >= options.steps {
        val_metrics = evaluate(&model, &data, options.batch, options.label_sigma)?;
    }
    bar.finish();
    let [train_loss, train_token_accuracy, train_pointing_accuracy] = recent.mean();
    Ok(TrainPolicyReport {
        steps: options.steps,
        train_samples: data.train.len(),
        val_samples: data.val.len(),
        train_loss,
        train_token_accuracy,
        val_loss: val_metrics.0,
        val_token_accuracy: val_metrics.1,
        train_pointing_accuracy,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use verispace_sim::{EnvConfig, Task};

    #[test]
    fn the_learning_rate_warms_up_holds_and_decays_to_zero() {
        let mut options: TrainPolicyOptions = serde_json::from_value(serde_json::json!({
            "data": "d", "out": "o", "tokenizer": "t", "steps": 100, "batch": 1,
            "lr": 1.0, "warmup": 10, "weight_decay": 0.0, "checkpoint_every": 10,
            "val_demos": 1, "label_sigma": 0.0, "pointing_weight": 0.0, "state_weight": 0.0,
            "seed": 0, "resume": false, "decay_steps": 20
        }))
        .unwrap();
        assert!((scheduled_lr(&options, 0, 4) - 0.5).abs() < 1e-12);
        assert_eq!(scheduled_lr(&options, 0, 50), 1.0);
        assert_eq!(scheduled_lr(&options, 0, 80), 1.0);
        assert!((scheduled_lr(&options, 0, 90) - 0.5).abs() < 1e-12);
        assert!((scheduled_lr(&options, 0, 99) - 0.05).abs() < 1e-12);
        // A run resumed at step 40 warms up again from there.
        assert!((scheduled_lr(&options, 40, 44) - 0.5).abs() < 1e-12);
        assert_eq!(scheduled_lr(&options, 40, 50), 1.0);
        options.decay_steps = 0;
        assert_eq!(scheduled_lr(&options, 0, 99), 1.0);
    }

    #[test]
    fn the_goal_offset_follows_the_phase_and_the_scale_standardises() {
        let demo = crate::collect::demonstrate(Task::Carrot, 0, 0.0, None, &EnvConfig::default())
            .unwrap()
            .unwrap();
        let held = demo.held.as_ref().unwrap();
        let grasp = held
            .iter()
            .position(|h| *h == Some(0))
            .expect("the expert grasps");
        let before = state_target(&demo, 0).unwrap();
        let during = state_target(&demo, grasp).unwrap();
        // Before the grasp the goal is the source, while it is held the target.
        assert_eq!(before[6], 0.0);
        assert_eq!(&before[7..10], &before[0..3]);
        assert_eq!(during[6], 1.0);
        for d in 0..3 {
            let target_minus_ee = during[3 + d] + during[d];
            assert!((during[7 + d] - target_minus_ee).abs() < 1e-4, "{during:?}");
        }
        // The held carrot is square to the fingers; at the start it is not, in general.
        assert!(during[10].abs() < 1e-3 && during[11] > 0.999, "{during:?}");
        assert!(during[12].abs() < 1e-3 && during[13] > 0.999, "{during:?}");
        let samples: Vec<Sample> = (0..demo.actions.len())
            .map(|t| Sample {
                demo: 0,
                t,
                tokens: [0; ACTION_DIM],
                points: Vec::new(),
                state: state_target(&demo, t),
            })
            .collect();
        let scale = state_scale(&samples);
        let n = samples.len() as f32;
        for d in 0..STATE_DIM {
            let values: Vec<f32> = samples
                .iter()
                .map(|s| s.state.unwrap()[d] / scale[d])
                .collect();
            let mean = values.iter().sum::<f32>() / n;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n;
            assert!((var - 1.0).abs() < 1e-3, "dimension {d}: variance {var}");
        }
    }

    #[test]
    fn points_land_on_the_patch_that_shows_the_object() {
        let demo = crate::collect::demonstrate(Task::Carrot, 0, 0.0, None, &EnvConfig::default())
            .unwrap()
            .unwrap();
        let heads = pointing_heads(std::slice::from_ref(&demo));
        assert_eq!(
            &heads[heads.len() - 2..],
            [GRIPPER_HEAD, GRIPPER_SHADOW_HEAD].map(String::from)
        );
        let cfg = PolicyConfig::tiny(1003, action_stats(demo.actions.iter()));
        let points = points(&demo, 0, &heads, &cfg);
        // Every object, the gripper and its shadow are in view at the start.
        assert_eq!(points.len(), demo.object_names.len() + 2);
        let carrot = heads.iter().position(|h| h == "carrot").unwrap();
        let point = points.iter().find(|p| p.head == carrot).unwrap();
        let total: f32 = point.weights.iter().map(|(_, w)| w).sum();
        assert!((total - 1.0).abs() < 1e-5, "{:?}", point.weights);
        assert!(point.weights.iter().any(|(p, _)| *p == point.patch));
        let patch = point.patch;
        // The carrot is orange: some pixel of its patch must be.
        let grid = cfg.vision.grid();
        let (w, h) = (demo.width, demo.height);
        let (row, col) = (patch / grid, patch % grid);
        let rgb = demo.frame_rgb(0);
        let orange = (row * h / grid..(row + 1) * h / grid).any(|y| {
            (col * w / grid..(col + 1) * w / grid).any(|x| {
                let p = &rgb[(y * w + x) * 3..][..3];
                p[0] > 180 && (60..150).contains(&p[1]) && p[2] < 60
            })
        });
        assert!(
            orange,
            "patch {patch} (row {row}, col {col}) shows no carrot"
        );
    }
}
