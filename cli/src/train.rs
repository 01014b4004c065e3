//! `verispace train`: the VeriSpace verifier on preference pairs from the base policy's own
//! samples, built as the paper builds them.
//!
//! **Data.** The expert demonstrations are replayed from their seeds (the same rollouts
//! `verispace collect` writes, DART noise included), so every step comes with the simulator's
//! privileged state. At every `stride`-th step the base policy samples `N` candidates at
//! temperature 1 for the frame; each candidate's label is its normalised RMSE to the expert's
//! action (each dimension divided by the policy's q01..q99 range, [`normalised_rmse`]), and
//! every pair of the `C(N, 2)` whose RMSEs differ by at least `margin` becomes a preference,
//! the lower RMSE winning ([`preference_pairs`]); near-ties are dropped, as in RoboMonkey. With
//! `--labels outcome` a pair is decided first by what each candidate costs the task: on a copy
//! of the episode the candidate is executed and the scripted expert finishes the task, and the
//! candidate after which it succeeds in fewer steps wins (one after which it fails loses to
//! any that succeeds); candidates of equal cost fall back on the RMSE ([`outcome_pairs`]), or
//! with `--labels cost` make no pair. The SGAR annotations of the step and of each candidate
//! come from `verispace_sim::annotate`.
//! With `--dagger-share` the replay executes the base policy's action (greedy, or sampled at
//! `--dagger-temperature`) on a share of the steps, so the examples also cover the states the
//! policy drives into; with `--dagger-verifier` that action is a trained verifier's pick among
//! `--dagger-k` samples, so they cover the states that verifier drives into.
//! With `--augment` the candidates are RoboMonkey's Gaussian augmentation of a few samples,
//! as the sampler's `augmentation` builds them, so the verifier learns to rank what it will be
//! given when the fabric serves it so. With `--data-cache` the data is stored and read back by
//! later runs with the same data options ([`data_cache`]).
//!
//! **Model.** The tiny configuration starts from the base policy's weights (its vision tower,
//! projector and decoder, as the paper's verifier starts from LLaVA), so the verifier takes the
//! policy's shape. Trained ([`TRAINED`]): LoRA on the decoder, the 3D modules (`scene.*`), the
//! projector, the reward head and the embedding of the candidates' action values
//! (`verispace_verifier::model::action`, without which the frozen action-token embeddings
//! leave the bins unordered), and with `--keypoint-tokens` the 3D keypoint embedding; the
//! vision tower (unless `--train-vision`), the policy's keypoint layer and the decoder's own
//! weights stay frozen.
//!
//! **Loss.** Bradley-Terry over all the step's pairs plus `lambda` times the reasoning
//! cross-entropy (see `verispace_verifier::model::prompt::ReasoningTargets`), and, with
//! `--error-aux`, a training-only regression of each candidate's difference from the expert's
//! action ([`TRAIN_ONLY`]). All `N` candidates continue one shared prefix, so no scene is
//! encoded twice. AdamW, linear warm-up to a constant rate. Validation pair accuracy is
//! measured through the serving path (`encode_prefix` then `score`) on held-out episodes
//! (other seeds).
//!
//! **Repeatable.** `--seed` draws the fresh weights (`verispace_nn::seeded`), the candidates
//! and the batch order, so the same command on the same data trains the same weights. The
//! outcome labels cost a timestep's candidates in parallel, which draws nothing at random, so
//! the thread count changes the time, not the result.
//!
//! **Plateau restarts.** A run can sit on the Bradley-Terry loss's ln 2 plateau, where every
//! candidate scores nearly alike, to its last step. With `--plateau-restarts` such a run (its
//! loss at least `--plateau-loss` at every checkpoint, [`never_left_the_plateau`]) trains
//! again on the same data from fresh weights and batch order of another seed
//! ([`attempt_seed`]); a run that went below the threshold at any checkpoint is exactly the
//! run it was without the guard.
//!
//! **Variants** (`--variant`) are the paper's ablations, trained by the same command:
//! `no-depth` (RGB only: the RoboMonkey-style verifier), `no-d3se`, `fps`, `voxel` and
//! `no-sgar` (no reasoning prompt, no reasoning loss).

pub mod data_cache;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{Device, Tensor};
use candle_nn::{Optimizer, VarMap};
use indicatif::ProgressBar;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use verispace_common::action::ACTION_DIM;
use verispace_common::{Action, Limits, Observation};
use verispace_nn::action_tokenizer::ActionStats;
use verispace_nn::policy::{self, BasePolicy};
use verispace_sampler::augment::AugmentConfig;
use verispace_sim::{annotate, EnvConfig, Episode, Task};
use verispace_verifier::model::checkpoint;
use verispace_verifier::model::objective::bradley_terry;
use verispace_verifier::model::prompt::{Reasoning, ReasoningTargets};
use verispace_verifier::model::scene::{Aggregation, RESIDUAL_ZERO_START};
use verispace_verifier::model::verispace::{ModelConfig, VeriSpace, TRAINED};

use crate::collect::{run_expert, Chooser, Dagger};
use crate::progress::{bar, warmup_lr, RunningMeans};
use data_cache::{DataKey, PreferenceData};

/// Seed of each task's first validation episode: far from the training seeds, which count up
/// from 0 like `verispace collect`'s.
pub const VAL_FIRST_SEED: u64 = 500_000;

/// The action dimensions the labels compare unless `--label-dims` says otherwise: translation,
/// yaw and gripper (see [`TrainOptions::label_dims`] for why roll and pitch are left out). The
/// flag's default spells the same list, as its help shows it. The `consensus` selection rule
/// compares candidates by the same dimensions.
pub const DEFAULT_LABEL_DIMS: [usize; 5] = verispace_common::selection::CONSENSUS_DIMS;

/// The model variants: VeriSpace and the paper's ablations.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum ModelVariant {
    /// The full model.
    Verispace,
    /// RGB only, no 3D anywhere (the RoboMonkey-style verifier, "without 3D input").
    NoDepth,
    /// Without the dual-path 3D scene encoding.
    NoD3se,
    /// FPS seeds without aggregation.
    Fps,
    /// Voxel aggregation.
    Voxel,
    /// Without spatially-grounded action reasoning (no prompt, no reasoning loss).
    NoSgar,
}

impl ModelVariant {
    pub fn slug(self) -> &'static str {
        match self {
            ModelVariant::Verispace => "verispace",
            ModelVariant::NoDepth => "no-depth",
            ModelVariant::NoD3se => "no-d3se",
            ModelVariant::Fps => "fps",
            ModelVariant::Voxel => "voxel",
            ModelVariant::NoSgar => "no-sgar",
        }
    }

    /// Applies the variant to the full model's configuration.
    pub fn apply(self, cfg: &mut ModelConfig) {
        match self {
            ModelVariant::Verispace => {}
            // The action point is embedded by D3SE's position encoding of depth: both
            // ablations lose it with the rest of the 3D input. The surface gap reads depth
            // without D3SE.
            ModelVariant::NoDepth => {
                cfg.use_depth = false;
                cfg.action_point = false;
                cfg.scene.sub_points = 1;
                cfg.surface_gap = false;
            }
            ModelVariant::NoD3se => {
                cfg.scene.d3se = false;
                cfg.action_point = false;
                cfg.scene.sub_points = 1;
            }
            ModelVariant::Fps => cfg.scene.aggregation = Aggregation::Fps,
            ModelVariant::Voxel => cfg.scene.aggregation = Aggregation::Voxel,
            ModelVariant::NoSgar => cfg.reasoning = Reasoning::Off,
        }
    }

    /// Whether the reasoning loss takes part.
    pub fn reasons(self) -> bool {
        self != ModelVariant::NoSgar
    }
}

/// What decides a preference pair.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Labels {
    /// The normalised RMSE to the expert's action (the paper's, after RoboMonkey).
    #[default]
    Rmse,
    /// The expert's steps to success after the candidate, the RMSE breaking ties.
    Outcome,
    /// The expert's steps to success after the candidate alone: candidates of equal cost make
    /// no pair, so every pair says which of two candidates costs the task less.
    Cost,
}

impl Labels {
    /// Whether every candidate is costed by a simulated completion.
    pub fn costed(self) -> bool {
        matches!(self, Labels::Outcome | Labels::Cost)
    }
}

/// How to train (the `verispace train` flags).
#[derive(Clone, Debug, Serialize, Deserialize, clap::Args)]
pub struct TrainOptions {
    /// The base policy checkpoint: its samples are the candidates, and the verifier starts
    /// from its vision tower, projector and decoder.
    #[arg(long, default_value = "models/policy")]
    pub policy: PathBuf,
    /// The checkpoint directory to write (and to resume from).
    #[arg(long, default_value = "models/verispace")]
    pub out: PathBuf,
    /// The model variant (the paper's ablations).
    #[arg(long, value_enum, default_value = "verispace")]
    pub variant: ModelVariant,
    /// Tasks, comma-separated (carrot, eggplant, stack, spoon).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "carrot,eggplant,stack,spoon"
    )]
    pub tasks: Vec<Task>,
    /// Demonstrations per task to train on (seeds from 0).
    #[arg(long, default_value_t = 24)]
    pub episodes: usize,
    /// Held-out demonstrations per task for validation (seeds from 500000).
    #[arg(long, default_value_t = 3)]
    pub val_episodes: usize,
    /// Use every `stride`-th step of each demonstration.
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    /// Candidates sampled per step (`N`; `C(N, 2)` pairs before near-ties are dropped).
    #[arg(long, default_value_t = 8)]
    pub candidates: usize,
    /// Sampling temperature of the candidates.
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f32,
    /// RoboMonkey's Gaussian augmentation of the candidates, built as `eval --augment` and the
    /// sampler's `augmentation` build them (default bounds and tolerances): this many initial
    /// samples at `--temperature`, the rest of the `--candidates` drawn from their
    /// per-dimension Gaussian with the gripper by their majority vote, duplicates dropped.
    /// A timestep whose initial samples all agree gives no example, since the fabric executes
    /// such a sample unscored. 0 samples all the candidates from the policy.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub augment: usize,
    /// Action dimensions the labels compare, comma-separated (0-2 translation, 3-5 roll, pitch,
    /// yaw, 6 gripper). The default leaves out roll and pitch, which the simulator's expert
    /// holds level: their q01..q99 range is a token-sized band around 0, so normalising by it
    /// would let the policy's sampling noise there outweigh centimetres of translation.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,5,6")]
    pub label_dims: Vec<usize>,
    /// Pairs whose normalised RMSEs differ by less than this are near-ties and dropped.
    #[arg(long, default_value_t = 0.01)]
    pub margin: f32,
    /// What decides each pair: `rmse` (the paper's label), `outcome` (the steps the
    /// scripted expert needs to finish the task after the candidate, on a copy of the
    /// episode; failing is worse than any success; equal counts are decided by the RMSE) or
    /// `cost` (those steps alone: equal counts make no pair). `outcome` and `cost` cost a
    /// simulated completion per candidate.
    #[arg(long, value_enum, default_value = "rmse")]
    #[serde(default)]
    pub labels: Labels,
    /// With `--labels outcome` or `cost`: control steps after each candidate that the base
    /// policy's greedy action drives before the expert takes over and finishes. The expert
    /// recovers at once from a gripper closed beside the object, so that early close costs it
    /// nothing; the policy that will act next in closed loop may not, and these steps charge
    /// the candidate for what the policy does from where it leaves the robot. Each costs a
    /// render and a policy step per candidate. 0 lets the expert finish from the candidate.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub policy_lead: usize,
    /// Noise on the demonstrations' executed translation, metres (as `verispace collect`).
    #[arg(long, default_value_t = 0.005)]
    pub noise: f32,
    /// Share of the replayed steps that execute the base policy's greedy action instead of the
    /// expert's (as `verispace collect --dagger-share`), so that the verifier also learns the
    /// states the policy drives the robot into. Every step keeps the expert's action as its
    /// label, so a rollout the policy spoils still gives examples.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub dagger_share: f32,
    /// Sampling temperature of the policy's action on the replayed steps it drives; 0 is
    /// its greedy action. At the candidates' `--temperature` the replay reaches the states
    /// that a verifier choosing among such samples drives into.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub dagger_temperature: f32,
    /// A verifier checkpoint that picks the policy's action on the replayed steps it drives,
    /// among `--dagger-k` samples at `--dagger-temperature`: the replay then reaches the
    /// states that verifier drives into, where the verifier trained here will have to choose
    /// (iterated DAgger, with the current verifier as the learner).
    #[arg(long)]
    #[serde(default)]
    pub dagger_verifier: Option<PathBuf>,
    /// Samples the `--dagger-verifier` chooses among.
    #[arg(long, default_value_t = 8)]
    #[serde(default = "default_dagger_k")]
    pub dagger_k: usize,
    /// Optimiser steps in all (a resumed run counts the steps already done).
    #[arg(long, default_value_t = 1500)]
    pub steps: usize,
    /// Timesteps (each with all its candidates and pairs) per optimiser step.
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Learning rate after the warm-up.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Linear warm-up steps.
    #[arg(long, default_value_t = 50)]
    pub warmup: usize,
    /// AdamW's decoupled weight decay.
    #[arg(long, default_value_t = 0.0)]
    pub weight_decay: f64,
    /// Weight of the reasoning cross-entropy (`lambda`).
    #[arg(long, default_value_t = 0.02)]
    pub lambda: f64,
    /// Weight of an auxiliary regression, by a training-only linear head on the mean hidden
    /// state of each candidate's action tokens, of the candidate's normalised difference from
    /// the expert's action in each `--label-dims` dimension (mean squared error). Bradley-Terry
    /// says only which of two candidates is nearer; this says by how much and where, so that
    /// the action tokens' states have to carry where the expert would go. 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub error_aux: f64,
    /// Share of the training timesteps whose colour image is replaced by a uniform grey before
    /// the scene is encoded (modality dropout), so that the ranking cannot rest on the RGB
    /// features alone and the 3D path has to carry it too; serving always sees the image.
    /// Drawn from a stream of its own, so the batch order is the one without it. Needs a
    /// variant with depth. 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub rgb_dropout: f64,
    /// Candidates per timestep whose step-3 reasoning is trained, drawn afresh at every step
    /// (the cross-entropy of all `N` would cost more than the scoring itself).
    #[arg(long, default_value_t = 2)]
    pub reasoning_candidates: usize,
    /// Steps between checkpoints (and validation).
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: usize,
    /// Serve the checkpoint that did best on the held-out episodes instead of the last one
    /// (early stopping): with `--labels outcome` or `cost` the one whose top-ranked candidate
    /// is most often among the cheapest, otherwise the one with the highest pair accuracy; a
    /// tie goes to the earlier checkpoint. The `--out` directory then holds that checkpoint,
    /// and its subdirectory `last` the last one, which `--resume` continues from.
    #[arg(long)]
    #[serde(default)]
    pub keep_best: bool,
    /// Seed of the fresh weights, the candidate sampling and the batch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fresh starts allowed to a run that never left the Bradley-Terry loss's ln 2 plateau
    /// (its mean over the 50 steps before each checkpoint at least `--plateau-loss` at every
    /// checkpoint): such a run scores every candidate nearly alike, and the one measured (seed
    /// 5 of the served recipe) chose worse than one unranked sample. A restart trains again on
    /// the same data from fresh weights and batch order drawn from another seed
    /// (`attempt_seed`); the last attempt is served whatever its loss. The guard judges a run
    /// only when it ends because earlier the runs that leave the plateau late and those that
    /// never do look alike, and it reads every checkpoint, not only the last, because with
    /// `--head-reads-action` the 50-step mean wanders above the threshold and back in runs
    /// that left the plateau early. 0 never restarts, as the checkpoints trained before this
    /// option did.
    #[arg(long, default_value_t = 2)]
    #[serde(default)]
    pub plateau_restarts: usize,
    /// The Bradley-Terry loss (mean of the 50 steps before a checkpoint) at or above which a
    /// checkpoint counts as on the plateau for `--plateau-restarts`. Of twelve logged runs
    /// with costed labels (`--labels outcome` and `cost`), the two that never left the plateau
    /// stayed at 0.679 and 0.693 or above at every checkpoint and the other ten fell to 0.664
    /// or less.
    #[arg(long, default_value_t = DEFAULT_PLATEAU_LOSS)]
    #[serde(default = "default_plateau_loss")]
    pub plateau_loss: f32,
    /// Let the reward head read the candidate's action tokens beside the score position (see
    /// `ModelConfig::reward_reads_action`); without it the head is the paper's.
    #[arg(long)]
    #[serde(default)]
    pub head_reads_action: bool,
    /// Give each candidate the 3D point it sends the gripper to (see
    /// `ModelConfig::action_point`); the `no-depth` and `no-d3se` variants never have it.
    #[arg(long)]
    #[serde(default)]
    pub action_point: bool,
    /// Points per patch side in the 3D position encoding (see `SceneConfig::sub_points`); 1
    /// is the paper's one point per patch. The `no-depth` and `no-d3se` variants ignore it.
    #[arg(long, default_value_t = 1)]
    #[serde(default = "one")]
    pub sub_points: usize,
    /// Start the scene encoding as the identity on the image (`SceneConfig::residual`, with
    /// the aggregation's projection and the position encoding's output layer at zero), so that
    /// the decoder first sees the seed patches' tokens as the base policy's decoder saw them
    /// and the 3D path can only add to them; the paper's encoding starts from fresh weights
    /// there, which replace the tokens the projector and the decoder were trained on. Needs
    /// GLA aggregation and depth (not `no-depth`, `fps` or `voxel`).
    #[arg(long)]
    #[serde(default)]
    pub residual_scene: bool,
    /// Seed tokens the scene encoding keeps (FPS); the configuration's default (32) keeps half
    /// of the tiny configuration's 64 patches, all of which RGB alone sees. The `no-depth`
    /// variant ignores it.
    #[arg(long)]
    #[serde(default)]
    pub scene_seeds: Option<usize>,
    /// Give each candidate the observed gripper opening (see `ModelConfig::gripper_state`).
    #[arg(long)]
    #[serde(default)]
    pub gripper_state: bool,
    /// Give each candidate the gap between the point it sends the gripper to and the surface
    /// under it, read from the depth map (see `ModelConfig::surface_gap`); the `no-depth`
    /// variant never has it.
    #[arg(long)]
    #[serde(default)]
    pub surface_gap: bool,
    /// Take the base policy's keypoint layer (frozen) and add its token and, with depth, the
    /// 3D keypoint token after the scene tokens (see `ModelConfig::keypoints`).
    #[arg(long)]
    #[serde(default)]
    pub keypoint_tokens: bool,
    /// Train the vision tower too (otherwise frozen at the policy's), so that the patch
    /// features can learn what tells candidates apart rather than what the policy needed.
    #[arg(long)]
    #[serde(default)]
    pub train_vision: bool,
    /// A directory that keeps the preference data: the first run that names it builds the
    /// data and stores it there, and later runs with the same data options (the base policy,
    /// the tasks, episodes, stride, candidates, labels, replay options and `--seed`) read it
    /// back instead of building it again, whatever their variant, model or optimiser options.
    /// A run whose data options differ from the stored ones is refused and told which.
    #[arg(long)]
    #[serde(default)]
    pub data_cache: Option<PathBuf>,
    /// Continue from the checkpoint in `--out`.
    #[arg(long)]
    pub resume: bool,
    /// Show progress bars on stderr.
    #[arg(skip = true)]
    #[serde(skip)]
    pub progress: bool,
}

fn one() -> usize {
    1
}

/// `--plateau-loss`'s default: below ln 2 = 0.693 by more than the 50-step mean's noise on
/// the plateau, above the losses that runs which left it ended at.
pub const DEFAULT_PLATEAU_LOSS: f32 = 0.67;

fn default_plateau_loss() -> f32 {
    DEFAULT_PLATEAU_LOSS
}

/// The seed of the fresh weights and batch order of `attempt` (0 for the first,
/// 1.. for `--plateau-restarts`): the first attempt's is `--seed` itself, so that a run the
/// guard never restarts trains the weights it trained before the guard existed, and the
/// restarts' are far from every seed a user counts up to.
pub fn attempt_seed(seed: u64, attempt: usize) -> u64 {
    seed.wrapping_add((attempt as u64) << 32)
}

/// The `--dagger-k` of checkpoints trained before it existed (which never read it).
fn default_dagger_k() -> usize {
    8
}

/// What training measured.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub variant: ModelVariant,
    pub steps: usize,
    pub train_timesteps: usize,
    pub train_pairs: usize,
    pub val_timesteps: usize,
    pub val_pairs: usize,
    /// Timesteps left out because every pair was a near-tie (or, with `--augment`, the
    /// initial samples all agreed).
    pub tied_timesteps: usize,
    /// Means over the last 50 steps.
    pub train_bt_loss: f32,
    pub train_reasoning_loss: f32,
    /// The `--error-aux` regression's mean squared error (0 when it is off).
    pub train_error_aux_loss: f32,
    pub train_pair_accuracy: f32,
    /// Fraction of held-out pairs the served model orders correctly.
    pub val_pair_accuracy: f32,
    /// Mean normalised RMSE to the expert of the held-out candidate the served model ranks
    /// first, against a uniformly random candidate's and the nearest candidate's: what the
    /// ranking is worth when one candidate is executed.
    pub val_chosen_error: f32,
    pub val_random_error: f32,
    pub val_oracle_error: f32,
    /// With `--labels outcome` or `cost`: the training pairs that the costs decide (the rest
    /// are equal-cost pairs decided by the RMSE), and the share of held-out timesteps whose
    /// top-ranked candidate is one of the cheapest, against a random candidate's chance.
    pub train_cost_pairs: Option<usize>,
    pub val_chosen_cheapest: Option<f32>,
    pub val_random_cheapest: Option<f32>,
    /// Seconds spent building the preference data, or reading it from `--data-cache`.
    pub data_seconds: f64,
    /// Whether the data was read from `--data-cache` rather than built.
    pub data_from_cache: bool,
    pub train_seconds: f64,
    /// The step of the checkpoint in `--out`, whose held-out figures the `val_` fields are:
    /// the last one, or with `--keep-best` the best one.
    pub served_step: usize,
    /// Every checkpoint's held-out validation, a resumed run's earlier ones included (of the
    /// served attempt only).
    pub checkpoints: Vec<CheckpointValidation>,
    /// The served attempt: 0 unless `--plateau-restarts` started the run again.
    pub attempt: usize,
    /// The final Bradley-Terry loss of each attempt that never left the plateau and was
    /// started again.
    pub plateaued_bt_losses: Vec<f32>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainState {
    /// The last checkpoint's step.
    step: usize,
    options: TrainOptions,
    /// Every checkpoint's held-out validation so far (of this attempt).
    #[serde(default)]
    checkpoints: Vec<CheckpointValidation>,
    /// The attempt the checkpoint belongs to (see `--plateau-restarts`); 0 in the states of
    /// runs trained before restarts existed.
    #[serde(default)]
    attempt: usize,
    /// The final Bradley-Terry losses of the attempts started again.
    #[serde(default)]
    plateaued_bt_losses: Vec<f32>,
}

/// One checkpoint's held-out validation, in the report and the training state.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct CheckpointValidation {
    pub step: usize,
    pub val_pair_accuracy: f32,
    pub val_chosen_cheapest: Option<f32>,
    /// The Bradley-Terry loss's mean over the 50 training steps before the checkpoint; none
    /// in the states of runs trained before it was kept.
    #[serde(default)]
    pub train_bt_loss: Option<f32>,
}

/// Whether an attempt with these checkpoints stayed on the ln 2 plateau for
/// `--plateau-restarts`: its loss at or above `plateau_loss` at every checkpoint whose loss is
/// known. One checkpoint below it is enough to count as having left, because a run that left
/// the plateau can wander back above the threshold in the 50 steps before a later checkpoint.
pub fn never_left_the_plateau(checkpoints: &[CheckpointValidation], plateau_loss: f32) -> bool {
    checkpoints
        .iter()
        .filter_map(|c| c.train_bt_loss)
        .all(|loss| loss >= plateau_loss)
}

impl CheckpointValidation {
    /// What `--keep-best` maximises.
    fn merit(&self) -> f32 {
        self.val_chosen_cheapest.unwrap_or(self.val_pair_accuracy)
    }

    /// The checkpoint `--keep-best` serves among `checkpoints`: the first of the best.
    fn best(checkpoints: &[CheckpointValidation]) -> Option<CheckpointValidation> {
        checkpoints
            .iter()
            .copied()
            .reduce(|best, c| if c.merit() > best.merit() { c } else { best })
    }
}

/// The directory under `--out` that holds the last checkpoint when `--keep-best` serves an
/// earlier one.
pub const LAST_CHECKPOINT: &str = "last";

/// One timestep: the observation, the candidates, their preferences and annotations.
#[derive(Serialize, Deserialize)]
pub struct Example {
    pub observation: Observation,
    pub candidates: Vec<Action>,
    /// Each candidate's normalised RMSE to the expert's action (its label).
    pub errors: Vec<f32>,
    /// With `--labels outcome` or `cost`, each candidate's cost: the steps the expert needs
    /// to finish the task after it, `None` where it fails.
    pub costs: Option<Vec<Option<usize>>>,
    /// `(winner, loser)` indices into `candidates`.
    pub pairs: Vec<(u32, u32)>,
    /// The expert's action at this step, which the labels measure against.
    pub expert: Action,
    /// SGAR steps 1 and 2 of the observation.
    pub grounding: String,
    pub relations: String,
    /// SGAR step 3 of each candidate.
    pub effects: Vec<String>,
}

impl Example {
    /// The reasoning targets with the step 3 of `count` candidates drawn by `rng`.
    fn reasoning(&self, count: usize, rng: &mut impl Rng) -> ReasoningTargets {
        let chosen =
            rand::seq::index::sample(rng, self.effects.len(), count.min(self.effects.len()));
        ReasoningTargets::new(
            &self.grounding,
            &self.relations,
            chosen.into_iter().map(|i| (i, self.effects[i].clone())),
        )
    }
}

/// The RMSE between `a` and the expert's `expert` over the dimensions `dims`, each divided by
/// its q01..q99 range (the gripper's range is 0..1), so that no dimension's units dominate.
pub fn normalised_rmse(a: &Action, expert: &Action, stats: &ActionStats, dims: &[usize]) -> f32 {
    a.scaled_rmse(expert, &stats.ranges(), dims)
}

/// `a - expert` in dimension `d`, divided by the dimension's q01..q99 range (the gripper's
/// is 0..1).
fn normalised_difference(a: &Action, expert: &Action, stats: &ActionStats, d: usize) -> f32 {
    (a.0[d] - expert.0[d]) / stats.range(d)
}

/// Prefix of the training-only weights (the `--error-aux` head): saved with the checkpoint so
/// that `--resume` continues them, never read when scoring.
pub const TRAIN_ONLY: &str = "train_aux.";

/// Mixed into the attempt's seed for `--rgb-dropout`'s draws, so that they come from a
/// stream of their own and leave the batch order as it is without the option.
const RGB_DROPOUT_STREAM: u64 = 0x52_47_42_44_52_4f_50;

/// `observation` with every pixel of its colour image a uniform mid-grey: what the scene
/// encoding reads for a timestep that `--rgb-dropout` draws, depth and state unchanged.
fn without_colour(observation: &Observation) -> Observation {
    let mut greyed = observation.clone();
    greyed.camera.rgb.fill(128);
    greyed
}

/// The `--error-aux` targets of `e`, `[k, dims]`: each candidate's normalised difference from
/// the expert's action in each label dimension.
fn error_targets(
    e: &Example,
    stats: &ActionStats,
    dims: &[usize],
    device: &Device,
) -> candle_core::Result<Tensor> {
    let values: Vec<f32> = e
        .candidates
        .iter()
        .flat_map(|c| {
            dims.iter()
                .map(move |&d| normalised_difference(c, &e.expert, stats, d))
        })
        .collect();
    Tensor::from_vec(values, (e.candidates.len(), dims.len()), device)
}

/// Every pair of `errors`' indices whose errors differ by at least `margin`, as `(winner,
/// loser)` with the lower error winning.
pub fn preference_pairs(errors: &[f32], margin: f32) -> Vec<(u32, u32)> {
    let mut pairs = Vec::new();
    for i in 0..errors.len() {
        for j in i + 1..errors.len() {
            if (errors[i] - errors[j]).abs() >= margin {
                pairs.push(if errors[i] < errors[j] {
                    (i as u32, j as u32)
                } else {
                    (j as u32, i as u32)
                });
            }
        }
    }
    pairs
}

/// Every pair of candidates whose `costs` differ, the cheaper winning (a failure, `None`,
/// loses to any success), and, where `errors` are given, of the rest every pair whose errors
/// differ by at least `margin`, the lower error winning, as `(winner, loser)`.
pub fn outcome_pairs(
    costs: &[Option<usize>],
    errors: Option<&[f32]>,
    margin: f32,
) -> Vec<(u32, u32)> {
    let cost = |i: usize| comparable_cost(costs[i]);
    let mut pairs = Vec::new();
    for i in 0..costs.len() {
        for j in i + 1..costs.len() {
            let (ci, cj) = (cost(i), cost(j));
            let i_wins = if ci != cj {
                ci < cj
            } else if let Some(errors) = errors.filter(|e| (e[i] - e[j]).abs() >= margin) {
                errors[i] < errors[j]
            } else {
                continue;
            };
            pairs.push(if i_wins {
                (i as u32, j as u32)
            } else {
                (j as u32, i as u32)
            });
        }
    }
    pairs
}

/// A candidate's cost as a number to compare: a failure (`None`) costs more than any success.
fn comparable_cost(cost: Option<usize>) -> usize {
    cost.unwrap_or(usize::MAX)
}

/// The examples of one task's demonstrations from `seeds`; also returns the number of
/// timesteps left out as all near-ties. An episode the expert fails on its own is not a
/// demonstration and gives none; one that `dagger` takes part in keeps every step.
pub fn build_examples(
    policy: &BasePolicy,
    dagger: Option<&Dagger>,
    options: &TrainOptions,
    task: Task,
    seeds: impl Iterator<Item = u64>,
    rng: &mut StdRng,
    bar: &ProgressBar,
) -> anyhow::Result<(Vec<Example>, usize)> {
    let env = EnvConfig::default();
    let stats = policy.config().action_stats.clone();
    let augmentation = (options.augment > 0).then(|| AugmentConfig {
        initial_samples: options.augment,
        ..AugmentConfig::default()
    });
    let mut examples = Vec::new();
    let mut tied = 0;
    for seed in seeds {
        let mut episode_examples = Vec::new();
        let mut episode_tied = 0;
        let mut t = 0usize;
        let mut failure: Option<anyhow::Error> = None;
        let counted = run_expert(
            task,
            seed,
            options.noise,
            dagger,
            &env,
            |episode, frame, expert| {
                let at = t;
                t += 1;
                if failure.is_some() || at % options.stride.max(1) != 0 {
                    return;
                }
                let built = (|| -> anyhow::Result<Option<Example>> {
                    let camera = episode.camera();
                    let input =
                        policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                    let candidates = if let Some(augmentation) = &augmentation {
                        let initial =
                            policy.sample(&input, options.augment, options.temperature, rng)?;
                        let proposal = augmentation.augment(&initial, options.candidates, rng);
                        if proposal.skip_verification {
                            return Ok(None);
                        }
                        proposal.candidates
                    } else {
                        policy.sample(&input, options.candidates, options.temperature, rng)?
                    };
                    let errors: Vec<f32> = candidates
                        .iter()
                        .map(|c| normalised_rmse(c, expert, &stats, &options.label_dims))
                        .collect();
                    let costs = if options.labels.costed() {
                        let greedy = |e: &Episode| -> anyhow::Result<Action> {
                            let frame = e.render();
                            let input = policy.input(
                                &frame.rgb,
                                frame.width,
                                frame.height,
                                task.instruction(),
                            )?;
                            Ok(policy.greedy(&input)?)
                        };
                        // Each candidate runs on its own copy of the episode and the policy's
                        // greedy steps draw nothing at random, so the candidates are costed
                        // in parallel (rayon, `RAYON_NUM_THREADS`) with the result of costing
                        // them one after another: the renders and policy steps of the lead
                        // are most of the data's time.
                        let costs = candidates
                            .par_iter()
                            .map(|c| episode.steps_after(c, options.policy_lead, greedy))
                            .collect::<anyhow::Result<Vec<_>>>()?;
                        Some(costs)
                    } else {
                        None
                    };
                    let pairs = match (&costs, options.labels) {
                        (Some(costs), Labels::Cost) => outcome_pairs(costs, None, options.margin),
                        (Some(costs), _) => outcome_pairs(costs, Some(&errors), options.margin),
                        (None, _) => preference_pairs(&errors, options.margin),
                    };
                    if pairs.is_empty() {
                        return Ok(None);
                    }
                    let notes: Vec<annotate::Annotation> = candidates
                        .iter()
                        .map(|c| {
                            annotate::annotate(task, episode.world(), camera, Some(&frame.depth), c)
                        })
                        .collect();
                    Ok(Some(Example {
                        observation: episode.observation("train", frame, 0),
                        candidates,
                        errors,
                        costs,
                        pairs,
                        expert: *expert,
                        grounding: notes[0].grounding.clone(),
                        relations: notes[0].relations.clone(),
                        effects: notes.into_iter().map(|n| n.effect).collect(),
                    }))
                })();
                match built {
                    Ok(Some(e)) => episode_examples.push(e),
                    Ok(None) => episode_tied += 1,
                    Err(e) => failure = Some(e),
                }
            },
        )?;
        if let Some(e) = failure {
            return Err(e.context(format!("{task} seed {seed}")));
        }
        if counted || dagger.is_some() {
            examples.extend(episode_examples);
            tied += episode_tied;
        } else {
            tracing::info!(%task, seed, "the expert failed this episode: not a demonstration");
        }
        bar.inc(1);
    }
    Ok((examples, tied))
}

/// Builds the training and held-out examples that `options` describe.
fn build_data(
    policy: &BasePolicy,
    dagger: Option<&Dagger>,
    options: &TrainOptions,
) -> anyhow::Result<PreferenceData> {
    let episodes = options.tasks.len() * (options.episodes + options.val_episodes);
    let data_bar = bar(episodes, options.progress, "demonstrations");
    data_bar.set_message("sampling candidates");
    let mut rng = StdRng::seed_from_u64(options.seed);
    let (mut train, mut val, mut tied) = (Vec::new(), Vec::new(), 0);
    for &task in &options.tasks {
        let (e, t) = build_examples(
            policy,
            dagger,
            options,
            task,
            0..options.episodes as u64,
            &mut rng,
            &data_bar,
        )?;
        train.extend(e);
        tied += t;
        let val_seeds = VAL_FIRST_SEED..VAL_FIRST_SEED + options.val_episodes as u64;
        let (e, t) = build_examples(
            policy, dagger, options, task, val_seeds, &mut rng, &data_bar,
        )?;
        val.extend(e);
        tied += t;
    }
    data_bar.finish_and_clear();
    Ok(PreferenceData { train, val, tied })
}

/// The full model's configuration shaped like `policy`: its vision tower and decoder (with
/// the tiny configuration's LoRA), the scene encoder in their widths, the options' head and
/// action point, and the variant applied.
pub fn model_config(policy: &BasePolicy, options: &TrainOptions) -> ModelConfig {
    let p = policy.config();
    let mut cfg = ModelConfig::tiny(p.decoder.vocab_size);
    cfg.vision = p.vision.clone();
    cfg.decoder = verispace_nn::decoder::DecoderConfig {
        lora: cfg.decoder.lora.clone(),
        ..p.decoder.clone()
    };
    cfg.scene.vision_width = cfg.vision.hidden_size;
    cfg.scene.decoder_width = cfg.decoder.hidden_size;
    cfg.reward_reads_action = options.head_reads_action;
    cfg.action_point = options.action_point;
    cfg.scene.sub_points = options.sub_points;
    cfg.scene.residual = options.residual_scene;
    if let Some(seeds) = options.scene_seeds {
        cfg.scene.seeds = seeds;
    }
    cfg.gripper_state = options.gripper_state;
    cfg.surface_gap = options.surface_gap;
    cfg.keypoints = if options.keypoint_tokens {
        p.keypoints
    } else {
        0
    };
    options.variant.apply(&mut cfg);
    cfg
}

/// Prefix of the vision tower's weights, trained with `--train-vision`.
const VISION_TOWER: &str = "vision_tower.";

/// Prefixes of the weights the verifier takes from the base policy.
const FROM_POLICY: [&str; 4] = [
    VISION_TOWER,
    "multi_modal_projector.",
    "language_model.",
    "keypoints.",
];

/// Sets the weights that a residual scene encoding starts at zero
/// ([`RESIDUAL_ZERO_START`], below the model's `scene.`) to zero: see `--residual-scene`.
fn start_scene_at_identity(weights: &VarMap, d3se: bool) -> anyhow::Result<()> {
    let data = weights.data().lock().expect("not poisoned");
    let mut zeroed = 0;
    for (name, var) in data.iter() {
        let in_scene = name.strip_prefix("scene.");
        if in_scene.is_some_and(|n| RESIDUAL_ZERO_START.iter().any(|z| n.starts_with(z))) {
            var.set(&var.zeros_like()?)?;
            zeroed += 1;
        }
    }
    // The projection's weight and, with D3SE, the output layer's weight and bias.
    let expected = if d3se { 3 } else { 1 };
    anyhow::ensure!(
        zeroed == expected,
        "expected {expected} scene weights to start at zero, found {zeroed}"
    );
    Ok(())
}

/// Copies the policy checkpoint's vision tower, projector, decoder and keypoint layer (those
/// of them the verifier has) into `weights`; every one must be there with the same shape.
fn init_from_policy(weights: &VarMap, policy_dir: &Path, device: &Device) -> anyhow::Result<()> {
    let path = policy_dir.join("model.safetensors");
    let policy = candle_core::safetensors::load(&path, device)
        .with_context(|| format!("reading {}", path.display()))?;
    let data = weights.data().lock().expect("not poisoned");
    for (name, var) in data.iter() {
        if !FROM_POLICY.iter().any(|p| name.starts_with(p)) {
            continue;
        }
        let tensor = policy.get(name).with_context(|| {
            format!(
                "{} has no {name}: is it a base policy checkpoint?",
                path.display()
            )
        })?;
        anyhow::ensure!(
            tensor.dims() == var.dims(),
            "{name}: the policy has shape {:?}, the verifier {:?}",
            tensor.dims(),
            var.dims()
        );
        var.set(tensor)?;
    }
    Ok(())
}

/// The share of `pairs` that `scores` order correctly, a tie counting half.
pub fn ordered_share(scores: &[f32], pairs: &[(u32, u32)]) -> f32 {
    let credit: f32 = pairs
        .iter()
        .map(|&(w, l)| {
            let (w, l) = (scores[w as usize], scores[l as usize]);
            if w > l {
                1.0
            } else if w == l {
                0.5
            } else {
                0.0
            }
        })
        .sum();
    credit / pairs.len().max(1) as f32
}

/// What the served model's scores are worth on held-out examples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Validation {
    /// The fraction of the pairs ordered correctly, ties counting half.
    pub pair_accuracy: f32,
    /// Mean label (normalised RMSE to the expert) of the top-scored candidate.
    pub chosen_error: f32,
    /// Mean label of a uniformly random candidate.
    pub random_error: f32,
    /// Mean label of the best candidate.
    pub oracle_error: f32,
    /// With outcome labels, the share of timesteps whose top-scored candidate costs the least
    /// (ties included), and a uniformly random candidate's chance of that.
    pub chosen_cheapest: Option<f32>,
    pub random_cheapest: Option<f32>,
}

/// Scores `examples` through the serving path (`encode_prefix` then `score`).
pub fn validate(model: &VeriSpace, examples: &[Example]) -> anyhow::Result<Validation> {
    let (mut right, mut all) = (0.0, 0usize);
    let (mut chosen, mut random, mut oracle) = (0.0f64, 0.0f64, 0.0f64);
    let (mut chosen_cheapest, mut random_cheapest, mut with_costs) = (0.0f64, 0.0f64, 0usize);
    for e in examples {
        let prefix = model.encode_prefix(&e.observation)?;
        let scores = model.score(&prefix, &e.candidates)?.scores;
        right += ordered_share(&scores, &e.pairs) * e.pairs.len() as f32;
        all += e.pairs.len();
        let top = (0..scores.len())
            .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
            .expect("an example has candidates");
        chosen += e.errors[top] as f64;
        random += e.errors.iter().map(|&x| x as f64).sum::<f64>() / e.errors.len() as f64;
        oracle += e.errors.iter().copied().fold(f32::INFINITY, f32::min) as f64;
        if let Some(costs) = &e.costs {
            let cost = |c: &Option<usize>| comparable_cost(*c);
            let least = costs
                .iter()
                .map(cost)
                .min()
                .expect("an example has candidates");
            let cheapest = costs.iter().filter(|c| cost(c) == least).count();
            chosen_cheapest += f64::from(u8::from(cost(&costs[top]) == least));
            random_cheapest += cheapest as f64 / costs.len() as f64;
            with_costs += 1;
        }
    }
    let share = |x: f64| (with_costs > 0).then(|| (x / with_costs as f64) as f32);
    let n = examples.len().max(1) as f64;
    Ok(Validation {
        pair_accuracy: right / all.max(1) as f32,
        chosen_error: (chosen / n) as f32,
        random_error: (random / n) as f32,
        oracle_error: (oracle / n) as f32,
        chosen_cheapest: share(chosen_cheapest),
        random_cheapest: share(random_cheapest),
    })
}

/// Builds the data, trains (or resumes), and writes the checkpoint to `options.out`.
pub fn train(options: &TrainOptions) -> anyhow::Result<TrainReport> {
    anyhow::ensure!(
        options.candidates >= 2,
        "--candidates must be at least 2 to make pairs"
    );
    anyhow::ensure!(options.batch >= 1, "--batch must be at least 1");
    anyhow::ensure!(
        options.augment <= options.candidates,
        "--augment {} must be at most --candidates {} (the initial samples are candidates)",
        options.augment,
        options.candidates
    );
    anyhow::ensure!(
        !options.label_dims.is_empty() && options.label_dims.iter().all(|&d| d < ACTION_DIM),
        "--label-dims must name action dimensions 0..{}, got {:?}",
        ACTION_DIM - 1,
        options.label_dims
    );
    anyhow::ensure!(
        (0.0..=1.0).contains(&options.dagger_share),
        "--dagger-share must be within 0..=1, got {}",
        options.dagger_share
    );
    crate::collect::check_dagger_temperature(options.dagger_temperature)?;
    if options.dagger_verifier.is_some() {
        anyhow::ensure!(
            options.dagger_share > 0.0,
            "--dagger-verifier chooses the policy's action on the replayed steps it drives: \
             set --dagger-share above 0"
        );
        anyhow::ensure!(
            options.dagger_temperature > 0.0,
            "--dagger-verifier needs --dagger-temperature above 0 (greedy samples are all one action)"
        );
        // The fabric's own bounds on k, as `check_dagger_temperature` uses its temperature's.
        let k = u32::try_from(options.dagger_k).unwrap_or(u32::MAX);
        verispace_common::validate::check_k(k, &Limits::default())
            .map_err(|e| anyhow::anyhow!("--dagger-k: {e}"))?;
    }
    anyhow::ensure!(
        options.policy_lead == 0 || options.labels.costed(),
        "--policy-lead {} adds policy steps to the costed labels' completions: \
         set --labels outcome or cost",
        options.policy_lead
    );
    anyhow::ensure!(
        options.error_aux.is_finite() && options.error_aux >= 0.0,
        "--error-aux must be a finite weight of at least 0, got {}",
        options.error_aux
    );
    anyhow::ensure!(
        (0.0..1.0).contains(&options.rgb_dropout),
        "--rgb-dropout must be a share within [0, 1), got {}",
        options.rgb_dropout
    );
    anyhow::ensure!(
        options.rgb_dropout == 0.0 || options.variant != ModelVariant::NoDepth,
        "--rgb-dropout {} would leave the no-depth variant nothing to see: it needs depth",
        options.rgb_dropout
    );
    anyhow::ensure!(
        !options.residual_scene
            || !matches!(
                options.variant,
                ModelVariant::NoDepth | ModelVariant::Fps | ModelVariant::Voxel
            ),
        "--residual-scene adds each seed's own token to the GLA aggregation, which the {} \
         variant does not have",
        options.variant.slug()
    );
    anyhow::ensure!(
        options.scene_seeds != Some(0),
        "--scene-seeds must keep at least 1 seed token"
    );
    anyhow::ensure!(
        (1..=8).contains(&options.sub_points),
        "--sub-points must be within 1..=8 (points per patch side), got {}",
        options.sub_points
    );
    anyhow::ensure!(
        options.plateau_loss.is_finite() && options.plateau_loss > 0.0,
        "--plateau-loss must be a finite loss above 0, got {}",
        options.plateau_loss
    );
    let device = Device::Cpu;
    // One policy samples the candidates and, with `--dagger-share`, drives the replay.
    let replay = Dagger {
        policy: policy::load_checkpoint(&options.policy, &device).with_context(|| {
            format!("loading the base policy from {}", options.policy.display())
        })?,
        share: options.dagger_share,
        temperature: options.dagger_temperature,
        chooser: match &options.dagger_verifier {
            Some(dir) => Some(Chooser {
                verifier: checkpoint::load(dir, &device).with_context(|| {
                    format!("loading the --dagger-verifier from {}", dir.display())
                })?,
                k: options.dagger_k,
            }),
            None => None,
        },
    };
    let policy = &replay.policy;
    let dagger = (replay.share > 0.0).then_some(&replay);
    let state_path = options.out.join("train_state.json");
    let last_dir = options.out.join(LAST_CHECKPOINT);
    let resumed: Option<TrainState> = if options.resume && state_path.exists() {
        Some(
            serde_json::from_str(&std::fs::read_to_string(&state_path)?)
                .with_context(|| format!("reading {}", state_path.display()))?,
        )
    } else {
        None
    };

    let started = Instant::now();
    let (data, data_from_cache) = match &options.data_cache {
        Some(dir) => {
            let key = DataKey::new(options)?;
            match data_cache::load(dir, &key)? {
                Some(data) => {
                    tracing::info!(cache = %dir.display(), "preference data read from the cache");
                    (data, true)
                }
                None => {
                    let data = build_data(policy, dagger, options)?;
                    data_cache::store(dir, &key, &data)?;
                    (data, false)
                }
            }
        }
        None => (build_data(policy, dagger, options)?, false),
    };
    let PreferenceData {
        train: train_set,
        val: val_set,
        tied,
    } = data;
    anyhow::ensure!(
        !train_set.is_empty(),
        "no training pairs: every timestep was a near-tie"
    );
    let data_seconds = started.elapsed().as_secs_f64();
    tracing::info!(
        train = train_set.len(),
        val = val_set.len(),
        tied,
        seconds = data_seconds,
        cached = data_from_cache,
        "preference data ready"
    );

    let cfg = model_config(policy, options);
    let stats = policy.config().action_stats.clone();
    let text = policy.text().clone();
    let (mut attempt, mut first_step, mut checkpoints, mut plateaued_bt_losses) = match resumed {
        Some(state) => (
            state.attempt,
            state.step,
            state.checkpoints,
            state.plateaued_bt_losses,
        ),
        None => (0, 0, Vec::new(), Vec::new()),
    };
    let save_state = |state: TrainState| -> anyhow::Result<()> {
        std::fs::write(&state_path, serde_json::to_string_pretty(&state)? + "\n")?;
        Ok(())
    };
    let train_bar = bar(options.steps, options.progress, "steps");
    let train_started = Instant::now();
    // Each pass is one attempt: the first, then one per `--plateau-restarts` restart.
    let (model, served, recent) = loop {
        let seed = attempt_seed(options.seed, attempt);
        let (model, mut weights) =
            checkpoint::init(cfg.clone(), text.clone(), stats.clone(), seed, &device)?;
        // Created before a resume loads the checkpoint, so that it is loaded too.
        let error_head = (options.error_aux > 0.0)
            .then(|| {
                candle_nn::linear(
                    model.config().decoder.hidden_size,
                    options.label_dims.len(),
                    verispace_nn::seeded::var_builder(
                        &weights,
                        seed,
                        candle_core::DType::F32,
                        &device,
                    )
                    .pp(TRAIN_ONLY)
                    .pp("error"),
                )
            })
            .transpose()?;
        if first_step > 0 {
            // A run with `--keep-best` left its last checkpoint beside the best one.
            let dir = if options.keep_best && last_dir.join("model.safetensors").exists() {
                &last_dir
            } else {
                &options.out
            };
            weights
                .load(dir.join("model.safetensors"))
                .with_context(|| format!("loading {}/model.safetensors", dir.display()))?
        } else {
            init_from_policy(&weights, &options.policy, &device)?;
            if options.residual_scene {
                start_scene_at_identity(&weights, cfg.scene.d3se)?
            }
        }
        let trainable: Vec<candle_core::Var> = {
            let data = weights.data().lock().expect("not poisoned");
            let mut names: Vec<&String> = data
                .keys()
                .filter(|n| {
                    TRAINED.iter().any(|p| n.starts_with(p))
                        || n.starts_with(TRAIN_ONLY)
                        || (options.train_vision && n.starts_with(VISION_TOWER))
                })
                .collect();
            names.sort();
            names.iter().map(|n| data[*n].clone()).collect()
        };
        let mut opt = candle_nn::AdamW::new(
            trainable,
            candle_nn::ParamsAdamW {
                lr: options.lr,
                weight_decay: options.weight_decay,
                ..Default::default()
            },
        )?;
        let mut order = StdRng::seed_from_u64(seed.wrapping_add(1 + first_step as u64));
        let mut dropout = StdRng::seed_from_u64(seed ^ RGB_DROPOUT_STREAM ^ first_step as u64);
        train_bar.set_position(first_step as u64);
        let mut recent = RunningMeans::<4>::default();
        // The checkpoint in `--out` and its validation, when this run measured it.
        let mut served: Option<(usize, Validation)> = None;
        for step in first_step..options.steps {
            opt.set_learning_rate(warmup_lr(options.lr, options.warmup, step));
            let mut losses = Vec::with_capacity(options.batch);
            let (mut bt_sum, mut ce_sum, mut aux_sum, mut right, mut pairs) =
                (0.0, 0.0, 0.0, 0.0, 0usize);
            for _ in 0..options.batch {
                let e = &train_set[order.random_range(0..train_set.len())];
                let reasoning = options
                    .variant
                    .reasons()
                    .then(|| e.reasoning(options.reasoning_candidates, &mut order));
                let greyed;
                let observation = if dropout.random_bool(options.rgb_dropout) {
                    greyed = without_colour(&e.observation);
                    &greyed
                } else {
                    &e.observation
                };
                let out = model.forward_train(observation, &e.candidates, reasoning.as_ref())?;
                let bt = bradley_terry(&out.scores, &e.pairs)?;
                let scores: Vec<f32> = out.scores.to_vec1()?;
                right += ordered_share(&scores, &e.pairs) * e.pairs.len() as f32;
                pairs += e.pairs.len();
                bt_sum += bt.to_scalar::<f32>()?;
                let mut loss = match out.reasoning_loss {
                    Some(ce) => {
                        ce_sum += ce.to_scalar::<f32>()?;
                        (bt + (ce * options.lambda)?)?
                    }
                    None => bt,
                };
                if let Some(head) = &error_head {
                    let targets = error_targets(e, &stats, &options.label_dims, &device)?;
                    let mse = (candle_nn::Module::forward(head, &out.action_hidden)? - targets)?
                        .sqr()?
                        .mean_all()?;
                    aux_sum += mse.to_scalar::<f32>()?;
                    loss = (loss + (mse * options.error_aux)?)?;
                }
                losses.push(loss);
            }
            let loss = (Tensor::stack(&losses, 0)?.sum_all()? / options.batch as f64)?;
            opt.backward_step(&loss)?;
            let n = options.batch as f32;
            recent.push([
                bt_sum / n,
                ce_sum / n,
                aux_sum / n,
                right / pairs.max(1) as f32,
            ]);
            let [bt, ce, aux, acc] = recent.mean();
            let val_accuracy = checkpoints.last().map_or(f32::NAN, |c| c.val_pair_accuracy);
            train_bar.set_message(format!(
                "bt {bt:.3}  reasoning {ce:.3}  pair acc {acc:.3}  val pair acc {val_accuracy:.3}"
            ));
            train_bar.inc(1);
            if (step + 1) % options.checkpoint_every.max(1) == 0 || step + 1 == options.steps {
                let v = validate(&model, &val_set)?;
                let record = CheckpointValidation {
                    step: step + 1,
                    val_pair_accuracy: v.pair_accuracy,
                    val_chosen_cheapest: v.chosen_cheapest,
                    train_bt_loss: Some(bt),
                };
                let best_before = CheckpointValidation::best(&checkpoints)
                    .map_or(f32::NEG_INFINITY, |b| b.merit());
                checkpoints.push(record);
                if options.keep_best {
                    checkpoint::save(&last_dir, &model, &stats, &text, &weights)?;
                }
                if !options.keep_best || record.merit() > best_before {
                    checkpoint::save(&options.out, &model, &stats, &text, &weights)?;
                    served = Some((step + 1, v));
                }
                save_state(TrainState {
                    step: step + 1,
                    options: options.clone(),
                    checkpoints: checkpoints.clone(),
                    attempt,
                    plateaued_bt_losses: plateaued_bt_losses.clone(),
                })?;
                tracing::info!(
                    attempt,
                    step = step + 1,
                    bt_loss = bt,
                    reasoning_loss = ce,
                    error_aux_loss = aux,
                    pair_accuracy = acc,
                    val_pair_accuracy = v.pair_accuracy,
                    val_chosen_error = v.chosen_error,
                    val_random_error = v.random_error,
                    val_oracle_error = v.oracle_error,
                    val_chosen_cheapest = ?v.chosen_cheapest,
                    val_random_cheapest = ?v.random_cheapest,
                    "checkpoint"
                );
            }
        }
        // Only an attempt that took its last step here is judged: its last checkpoint's loss
        // window is this process's, not empty.
        let final_bt = recent.mean()[0];
        let plateaued = first_step < options.steps
            && never_left_the_plateau(&checkpoints, options.plateau_loss);
        if !plateaued || attempt >= options.plateau_restarts {
            if plateaued {
                tracing::warn!(
                    attempt,
                    bt_loss = final_bt,
                    "the last attempt never left the plateau either; serving it"
                );
            }
            break (model, served, recent);
        }
        tracing::warn!(
            attempt,
            bt_loss = final_bt,
            plateau_loss = options.plateau_loss,
            "the Bradley-Terry loss never left its ln 2 plateau: starting again from fresh weights"
        );
        plateaued_bt_losses.push(final_bt);
        attempt += 1;
        first_step = 0;
        checkpoints.clear();
        // A resume from here starts the new attempt rather than reloading the plateaued one.
        save_state(TrainState {
            step: 0,
            options: options.clone(),
            checkpoints: Vec::new(),
            attempt,
            plateaued_bt_losses: plateaued_bt_losses.clone(),
        })?;
    };
    let (served_step, val) = match served {
        Some(served) => served,
        // The best checkpoint is an earlier run's: validate it again.
        None => match CheckpointValidation::best(&checkpoints).filter(|_| options.keep_best) {
            Some(best) => {
                let served = checkpoint::load(&options.out, &device)?;
                (best.step, validate(&served, &val_set)?)
            }
            None => (first_step, validate(&model, &val_set)?),
        },
    };
    train_bar.finish();
    let [train_bt_loss, train_reasoning_loss, train_error_aux_loss, train_pair_accuracy] =
        recent.mean();
    Ok(TrainReport {
        variant: options.variant,
        steps: options.steps,
        train_timesteps: train_set.len(),
        train_pairs: train_set.iter().map(|e| e.pairs.len()).sum(),
        val_timesteps: val_set.len(),
        val_pairs: val_set.iter().map(|e| e.pairs.len()).sum(),
        tied_timesteps: tied,
        train_bt_loss,
        train_reasoning_loss,
        train_error_aux_loss,
        train_pair_accuracy,
        val_pair_accuracy: val.pair_accuracy,
        val_chosen_error: val.chosen_error,
        val_random_error: val.random_error,
        val_oracle_error: val.oracle_error,
        train_cost_pairs: options.labels.costed().then(|| {
            train_set
                .iter()
                .filter_map(|e| e.costs.as_ref().map(|c| (c, &e.pairs)))
                .map(|(costs, pairs)| {
                    pairs
                        .iter()
                        .filter(|&&(w, l)| costs[w as usize] != costs[l as usize])
                        .count()
                })
                .sum()
        }),
        val_chosen_cheapest: val.chosen_cheapest,
        val_random_cheapest: val.random_cheapest,
        data_seconds,
        data_from_cache,
        train_seconds: train_started.elapsed().as_secs_f64(),
        served_step,
        checkpoints,
        attempt,
        plateaued_bt_losses,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_label_dims_flag_defaults_to_the_default_label_dims() {
        #[derive(clap::Parser)]
        struct Train {
            #[command(flatten)]
            options: TrainOptions,
        }
        let parsed = <Train as clap::Parser>::try_parse_from(["train"]).expect("defaults parse");
        assert_eq!(parsed.options.label_dims, DEFAULT_LABEL_DIMS);
    }

    fn stats() -> ActionStats {
        ActionStats {
            q01: [-0.03, -0.03, -0.03, -0.01, -0.01, -0.2, 0.0],
            q99: [0.03, 0.03, 0.03, 0.01, 0.01, 0.2, 1.0],
            mask: [true, true, true, true, true, true, false],
        }
    }

    #[test]
    fn rmse_is_normalised_per_dimension_over_the_chosen_ones() {
        let all: Vec<usize> = (0..ACTION_DIM).collect();
        let expert = Action([0.03, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        // 0.06 m off in x is one full range; so is a flipped gripper.
        let x_off = Action([-0.03, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let grip_off = Action([0.03, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let expected = (1.0f32 / 7.0).sqrt();
        assert!((normalised_rmse(&x_off, &expert, &stats(), &all) - expected).abs() < 1e-6);
        assert!((normalised_rmse(&grip_off, &expert, &stats(), &all) - expected).abs() < 1e-6);
        assert_eq!(normalised_rmse(&expert, &expert, &stats(), &all), 0.0);
        // A roll the dimensions leave out costs nothing.
        let rolled = Action([0.03, 0.0, 0.0, 0.01, 0.0, 0.0, 1.0]);
        assert_eq!(
            normalised_rmse(&rolled, &expert, &stats(), &DEFAULT_LABEL_DIMS),
            0.0
        );
        assert!(normalised_rmse(&rolled, &expert, &stats(), &all) > 0.1);
    }

    #[test]
    fn pairs_prefer_the_lower_error_and_drop_near_ties() {
        let errors = [0.30, 0.10, 0.105, 0.50];
        let pairs = preference_pairs(&errors, 0.01);
        // C(4, 2) = 6, minus the (1, 2) near-tie.
        assert_eq!(pairs.len(), 5);
        assert!(!pairs.contains(&(1, 2)) && !pairs.contains(&(2, 1)));
        for (w, l) in &pairs {
            assert!(errors[*w as usize] < errors[*l as usize]);
        }
        assert!(pairs.contains(&(1, 0)) && pairs.contains(&(0, 3)));
        assert!(preference_pairs(&[0.2, 0.2, 0.2], 0.01).is_empty());
    }

    #[test]
    fn outcome_pairs_follow_the_costs_and_the_rmse_only_between_equal_costs() {
        // Candidate 2 fails; 0 and 3 cost the same and their RMSEs are a near-tie.
        let costs = [Some(10), Some(12), None, Some(10)];
        let errors = [0.5, 0.1, 0.0, 0.505];
        let mut pairs = outcome_pairs(&costs, Some(&errors), 0.01);
        pairs.sort();
        assert_eq!(pairs, vec![(0, 1), (0, 2), (1, 2), (3, 1), (3, 2)]);
        let errors = [0.5, 0.1, 0.0, 0.7];
        assert!(outcome_pairs(&costs, Some(&errors), 0.01).contains(&(0, 3)));
        // Without the RMSE, the equal costs of 0 and 3 make no pair however far apart.
        let mut pairs = outcome_pairs(&costs, None, 0.01);
        pairs.sort();
        assert_eq!(pairs, vec![(0, 1), (0, 2), (1, 2), (3, 1), (3, 2)]);
    }

    #[test]
    fn ties_count_half() {
        let pairs = [(0, 1), (1, 2), (0, 2), (2, 3)];
        // Right, tied, right, wrong.
        let share = ordered_share(&[3.0, 1.0, 1.0, 2.0], &pairs);
        assert!((share - 2.5 / 4.0).abs() < 1e-6, "{share}");
        assert_eq!(ordered_share(&[0.0; 4], &pairs), 0.5);
    }

    #[test]
    fn every_variant_changes_what_it_names() {
        let base = ModelConfig::tiny(300);
        for v in [
            ModelVariant::NoDepth,
            ModelVariant::NoD3se,
            ModelVariant::Fps,
            ModelVariant::Voxel,
            ModelVariant::NoSgar,
        ] {
            let mut cfg = base.clone();
            v.apply(&mut cfg);
            assert_ne!(cfg, base, "{}", v.slug());
        }
        assert!(!ModelVariant::NoSgar.reasons() && ModelVariant::NoDepth.reasons());
    }

    #[test]
    fn one_checkpoint_below_the_threshold_counts_as_having_left_the_plateau() {
        let at = |losses: &[Option<f32>]| -> Vec<CheckpointValidation> {
            losses
                .iter()
                .enumerate()
                .map(|(i, &train_bt_loss)| CheckpointValidation {
                    step: 250 * (i + 1),
                    val_pair_accuracy: 0.5,
                    val_chosen_cheapest: None,
                    train_bt_loss,
                })
                .collect()
        };
        // Seed 7's first attempt with the head that reads the action: it left the plateau
        // by step 500 and its last 50-step mean was above the threshold again.
        let wandered = at(&[0.686, 0.648, 0.659, 0.681, 0.654, 0.675].map(Some));
        assert!(!never_left_the_plateau(&wandered, DEFAULT_PLATEAU_LOSS));
        // Seed 7's first attempt with the paper's head, on the plateau to the end.
        let stayed = at(&[0.693, 0.690, 0.693, 0.692, 0.692, 0.682].map(Some));
        assert!(never_left_the_plateau(&stayed, DEFAULT_PLATEAU_LOSS));
        // Checkpoints from before the loss was kept are not read.
        let resumed = at(&[None, None, Some(0.688)]);
        assert!(never_left_the_plateau(&resumed, DEFAULT_PLATEAU_LOSS));
        assert!(!never_left_the_plateau(&resumed, 0.69));
    }
}
