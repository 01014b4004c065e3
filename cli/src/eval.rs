//! `verispace eval`: the paper's tables on the embedded tasks, with fixed seeds.
//!
//! Every cell runs `episodes` episodes per task on the seeds from
//! [`crate::bench::sim::EVAL_FIRST_SEED`] (never used for training). At every step the method
//! picks the action: `base` is the policy alone, greedy (temperature 0, `k = 1`); `medoid`
//! samples `k` candidates at `--temperature` and sends the one nearest the others, a baseline
//! that chooses without a verifier; a verifier method samples `k` candidates at
//! `--temperature` and sends the verifier's argmax, `k = 1` being plain sampling. The step
//! time is the decision's compute in this one process: the policy's sampling, then the
//! verifier's prefix and scoring (the fabric overlaps the prefix with the sampling; the demo
//! reports the fabric's own latency). Success rates come with 95 % Wilson intervals.
//!
//! Verifier checkpoints live in `--models`: `verispace` for the full model and
//! `verispace-<variant>` for each ablation (`no-depth` is also the RoboMonkey-style verifier:
//! the same architecture and training without depth), as `verispace train --variant` writes
//! them. A table whose checkpoint is missing is an error that names it. With `--ensemble`,
//! each verifier method scores with its checkpoint from `--models` and the same-named one from
//! every further directory, and chooses by the mean of their scores.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::Device;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use verispace_common::selection::{Selection, Selector};
use verispace_common::{Action, Observation};
use verispace_nn::action_tokenizer::ActionStats;
use verispace_nn::policy::BasePolicy;
use verispace_sampler::augment::AugmentConfig;
use verispace_sampler::policy::Proposal;
use verispace_sim::{EnvConfig, Episode, Task, Variant};
use verispace_verifier::model::checkpoint;
use verispace_verifier::model::verispace::VeriSpace;

use crate::bench::sim::EVAL_FIRST_SEED;
use crate::train::ModelVariant;

/// The served verifier set: VeriSpace (`verispace/`) and its ablations, trained on the
/// candidates of the served policy ([`verispace_sampler::native::DEFAULT_CHECKPOINT`]) with
/// outcome labels that include four of that policy's own steps (`train --policy-lead 4`).
pub const SERVED_VERIFIERS: &str = "models/verifiers-policy-lead";

/// The paper's tables.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Table {
    /// Base (k = 1), the samples' medoid (k = 8, no verifier), RoboMonkey-style (no depth,
    /// k = 8) and VeriSpace (k = 8) per task.
    Main,
    /// VeriSpace's success and step time over k, beside the samples' medoid at each k (no
    /// verifier).
    KScaling,
    /// The ablations at k = 8.
    Ablations,
    /// Base against VeriSpace (k = 8) on the out-of-distribution variants.
    Ood,
    /// The out-of-distribution variants with RGB alone (the RoboMonkey-style verifier, k = 8)
    /// and the samples' medoid (k = 8, no verifier) beside base and VeriSpace: whether the 3D
    /// input, or a verifier at all, helps where the scene departs from the training data. Not
    /// among the default tables, which follow the paper's.
    OodNoDepth,
}

/// How to evaluate (the `verispace eval` flags).
#[derive(Clone, Debug, clap::Args)]
pub struct EvalOptions {
    /// Episodes per task in every cell.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Tables to produce, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "main,k-scaling,ablations,ood"
    )]
    pub tables: Vec<Table>,
    /// Tasks, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "carrot,eggplant,stack,spoon"
    )]
    pub tasks: Vec<Task>,
    /// The base policy checkpoint. The default is the served one, which
    /// `deploy/reproduce-policy.sh` trains from nothing.
    #[arg(long, default_value = verispace_sampler::native::DEFAULT_CHECKPOINT)]
    pub policy: PathBuf,
    /// The directory of the verifier checkpoints (`verispace`, `verispace-<variant>`). The
    /// default is the served set, trained on the default policy's candidates with outcome
    /// labels that include its own next steps; `models` holds the set trained on the first
    /// policy (`models/policy`).
    #[arg(long, default_value = SERVED_VERIFIERS)]
    pub models: PathBuf,
    /// Further directories laid out like `--models`, comma-separated: each verifier method
    /// then scores its candidates with its checkpoint from `--models` and the same-named one
    /// from each of these, and chooses by the mean of their scores. The scores are
    /// Bradley-Terry logits, so their mean is the log of the members' geometric-mean odds, and
    /// unlike a normalisation over the candidate set, one candidate's mean does not depend on
    /// which others were scored with it. Cells of an ensemble carry `+ensemble-N` (N members in
    /// all) in their method name.
    #[arg(long, value_delimiter = ',')]
    pub ensemble: Vec<PathBuf>,
    /// Candidate sampling temperature of the verifier methods. Cells at a temperature other
    /// than 1 carry it in their method name (`+temperature-0.5`).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f32,
    /// How the verifier methods choose from the scores: `argmax` (the paper's rule),
    /// `gripper-majority` (the highest score among the candidates whose gripper command most
    /// candidates give) or `consensus` (the score and the samples' agreement weighed equally,
    /// by the base policy's action ranges; the coordinator's `selection` of that name). Cells
    /// of a rule other than the argmax carry it in their method name.
    #[arg(long, default_value = "argmax")]
    pub selection: Selection,
    /// RoboMonkey's Gaussian augmentation of the verifier methods' candidates (the sampler's
    /// `augmentation` with its default bounds and tolerances): this many initial samples at
    /// `--temperature`, the rest of the `k` drawn from their per-dimension Gaussian with the
    /// gripper by their majority vote, and the first sample executed unscored when they all
    /// agree. 0 samples all `k` from the policy. Cells with it carry `+augmented-N` in their
    /// method name.
    #[arg(long, default_value_t = 0)]
    pub augment: usize,
    /// Candidate counts of the k-scaling table, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8,16,32")]
    pub ks: Vec<usize>,
    /// Episodes run at once (each on its own thread).
    #[arg(long, default_value_t = default_workers())]
    pub workers: usize,
    /// Write the cells as JSON here, after every measured cell, so that an interrupted run
    /// keeps what it measured: run it again with this file in `--reuse` to go on from there.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the tables as Markdown here.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Write the k-scaling plot (PNG) here.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Cells already measured, in JSON files that `--json` wrote, comma-separated: a cell
    /// whose method, task, variant, k and episode count match one of them is taken from it
    /// instead of being run again, and shows in the tables, the JSON and the plot as measured
    /// there. The files must come from the same checkpoints, which the cells do not record
    /// (their method names carry the temperature, the augmentation, the selection rule and the
    /// ensemble's size);
    /// with the seeds and sampling streams fixed, running such a cell again would run the
    /// same episodes.
    #[arg(long, value_delimiter = ',')]
    pub reuse: Vec<PathBuf>,
    /// Show a progress bar on stderr.
    #[arg(skip = true)]
    pub progress: bool,
}

/// One worker per core.
fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// One measured cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// `base`, `medoid`, `robomonkey`, `verispace` or `verispace-<ablation>`, with the
    /// temperature, `+augmented-N`, the selection rule and `+ensemble-N` appended where the run
    /// had them (see [`Method::name`]).
    pub method: String,
    pub task: String,
    /// The simulator variant (`nominal` outside the out-of-distribution table).
    pub variant: String,
    pub k: usize,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub ci95: [f64; 2],
    /// Median decision time per step, milliseconds.
    pub p50_step_ms: f64,
}

/// A method: the policy alone, the medoid of the policy's `k` samples, or the policy's `k`
/// samples ranked by a verifier and chosen from by a selection rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    Base,
    /// The sample nearest the others ([`medoid`]), at this sampling temperature.
    Medoid {
        temperature: f32,
    },
    Verifier {
        variant: ModelVariant,
        /// The candidates' sampling temperature.
        temperature: f32,
        selection: Selection,
        /// Initial samples of the Gaussian augmentation; 0 when the `k` are all sampled.
        augment: usize,
        /// Checkpoints whose scores are averaged: 1, or 1 plus the `--ensemble` directories.
        members: usize,
    },
}

impl Method {
    /// The name cells and tables carry: the verifier's, with the temperature, the augmentation,
    /// the selection rule and the ensemble appended when they are not the default
    /// (`verispace+temperature-0.5+augmented-5+gripper-majority+ensemble-2`).
    pub fn name(self) -> String {
        let (variant, temperature, selection, augment, members) = match self {
            Method::Base => return "base".into(),
            Method::Medoid { temperature } if temperature != 1.0 => {
                return format!("medoid+temperature-{temperature}")
            }
            Method::Medoid { .. } => return "medoid".into(),
            Method::Verifier {
                variant,
                temperature,
                selection,
                augment,
                members,
            } => (variant, temperature, selection, augment, members),
        };
        let mut name = match variant {
            ModelVariant::Verispace => "verispace".into(),
            ModelVariant::NoDepth => "robomonkey".into(),
            v => format!("verispace-{}", v.slug()),
        };
        if temperature != 1.0 {
            name += &format!("+temperature-{temperature}");
        }
        if augment > 0 {
            name += &format!("+augmented-{augment}");
        }
        if selection != Selection::Argmax {
            name += &format!("+{selection}");
        }
        if members > 1 {
            name += &format!("+ensemble-{members}");
        }
        name
    }

    /// How the method chooses among its candidates: the selection rule, and the sampler's
    /// augmentation with its defaults when the method has one (the draws come from each
    /// episode's stream). The base policy and the medoid have neither.
    pub fn choice(self) -> (Selection, Option<AugmentConfig>) {
        match self {
            Method::Base | Method::Medoid { .. } => (Selection::Argmax, None),
            Method::Verifier {
                selection, augment, ..
            } => (
                selection,
                (augment > 0).then(|| AugmentConfig {
                    initial_samples: augment,
                    ..AugmentConfig::default()
                }),
            ),
        }
    }

    /// The checkpoint directory of a verifier method under `models`.
    pub fn checkpoint(self, models: &Path) -> Option<PathBuf> {
        match self {
            Method::Base | Method::Medoid { .. } => None,
            Method::Verifier {
                variant: ModelVariant::Verispace,
                ..
            } => Some(models.join("verispace")),
            Method::Verifier { variant, .. } => {
                Some(models.join(format!("verispace-{}", variant.slug())))
            }
        }
    }

    /// The checkpoint directories whose scores a verifier method averages: its checkpoint
    /// under `models`, then the same-named one under each of `ensemble`; none for the base
    /// policy and the medoid.
    pub fn checkpoints(self, models: &Path, ensemble: &[PathBuf]) -> Vec<PathBuf> {
        std::iter::once(models)
            .chain(ensemble.iter().map(PathBuf::as_path))
            .filter_map(|dir| self.checkpoint(dir))
            .collect()
    }
}

/// The 95 % Wilson score interval of `successes` out of `n`.
pub fn wilson(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959964f64;
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z / (1.0 + z * z / n) * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// What one episode gave: success, and the decision time of each step in milliseconds.
pub struct EpisodeResult {
    pub success: bool,
    pub step_ms: Vec<f64>,
}

/// How a verifier method chooses each action: the verifiers whose scores it averages (one
/// outside an ensemble), its selection rule, and the Gaussian augmentation of the candidates
/// when there is one.
#[derive(Clone, Copy)]
pub struct Chooser<'a> {
    pub verifiers: &'a [&'a VeriSpace],
    pub selector: Selector,
    pub augmentation: Option<&'a AugmentConfig>,
}

/// How each step of an episode picks its action.
#[derive(Clone, Copy)]
pub enum Decision<'a> {
    /// The policy's greedy action.
    Greedy,
    /// The medoid of `k` samples: the samples' consensus, with no verifier.
    Medoid,
    /// One of `k` candidates, chosen from with verifiers.
    Verified(Chooser<'a>),
}

/// The index of the candidate nearest the others: the least summed distance to them, by the
/// distance `verispace train` labels its preference pairs with (the RMSE over its default
/// `--label-dims`, scaled by the policy's action statistics), which the `consensus` selection
/// rule weighs as well. It is the samples' consensus, chosen without looking at the scene; ties
/// go to the lower index.
pub fn medoid(candidates: &[Action], stats: &ActionStats) -> Option<usize> {
    let spread = selector(Selection::Consensus, stats).distances_to_others(candidates);
    (0..spread.len()).min_by(|&a, &b| spread[a].total_cmp(&spread[b]))
}

/// The selector of `rule` with the policy's action ranges, which every rule accepts.
pub fn selector(rule: Selection, stats: &ActionStats) -> Selector {
    Selector::new(rule, Some(stats.ranges()))
        .expect("an action tokenizer's statistics have q01 below q99")
}

/// Runs one episode of `task` under `variant` from `seed`, each step's action picked by
/// `decision` from `k` candidates (samples at `temperature`, or their augmentation).
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    env: &EnvConfig,
    policy: &BasePolicy,
    decision: Decision,
    k: usize,
    temperature: f32,
    task: Task,
    variant: Variant,
    seed: u64,
    rng: &mut StdRng,
) -> anyhow::Result<EpisodeResult> {
    let mut episode = Episode::new(task, variant, seed, env);
    let mut step_ms = Vec::new();
    while !episode.done() {
        let frame = episode.render();
        let observation = matches!(decision, Decision::Verified(_))
            .then(|| episode.observation("eval", &frame, 0));
        let started = Instant::now();
        let input = policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
        let action: Action = match (decision, observation) {
            (Decision::Medoid, _) => {
                let candidates = policy.sample(&input, k, temperature, rng)?;
                let stats = policy.action_tokenizer().stats();
                candidates[medoid(&candidates, stats).context("k is at least 1")?]
            }
            (Decision::Verified(chooser), Some(observation)) => {
                let proposal = match chooser.augmentation {
                    Some(augmentation) => {
                        let initial = policy.sample(
                            &input,
                            augmentation.initial_samples,
                            temperature,
                            rng,
                        )?;
                        augmentation.augment(&initial, k, rng)
                    }
                    None => Proposal {
                        candidates: policy.sample(&input, k, temperature, rng)?,
                        skip_verification: false,
                    },
                };
                if proposal.skip_verification {
                    proposal.candidates[0]
                } else {
                    verifier_choice(
                        chooser.verifiers,
                        &chooser.selector,
                        &observation,
                        &proposal.candidates,
                    )?
                }
            }
            _ => policy.greedy(&input)?,
        };
        step_ms.push(started.elapsed().as_secs_f64() * 1e3);
        episode.step(&action);
    }
    Ok(EpisodeResult {
        success: episode.success(),
        step_ms,
    })
}

/// The candidate that `selector` chooses for `observation` from the mean of `verifiers'`
/// scores.
pub fn verifier_choice(
    verifiers: &[&VeriSpace],
    selector: &Selector,
    observation: &Observation,
    candidates: &[Action],
) -> anyhow::Result<Action> {
    let scores: Vec<Option<f32>> = mean_scores(verifiers, observation, candidates)?
        .into_iter()
        .map(Some)
        .collect();
    let best = selector
        .select(candidates, &scores)
        .context("the verifier returned no score")?;
    Ok(candidates[best])
}

/// Each candidate's score for `observation`, averaged over `verifiers`.
pub fn mean_scores(
    verifiers: &[&VeriSpace],
    observation: &Observation,
    candidates: &[Action],
) -> anyhow::Result<Vec<f32>> {
    anyhow::ensure!(!verifiers.is_empty(), "no verifier to score with");
    let mut sums = vec![0f32; candidates.len()];
    for verifier in verifiers {
        let prefix = verifier.encode_prefix(observation)?;
        let scores = verifier.score(&prefix, candidates)?.scores;
        anyhow::ensure!(
            scores.len() == candidates.len(),
            "the verifier gave {} scores for {} candidates",
            scores.len(),
            candidates.len()
        );
        for (sum, score) in sums.iter_mut().zip(scores) {
            *sum += score;
        }
    }
    Ok(sums
        .into_iter()
        .map(|sum| sum / verifiers.len() as f32)
        .collect())
}

/// The sampling stream of the episode from `seed` in a cell of `k` candidates.
fn episode_stream(k: usize, seed: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ k as u64
}

/// Runs `episodes` episodes (`run(i)` for `i` in `0..episodes`) on `workers` threads and
/// returns their results in episode order; the first error stops the others at their next
/// episode.
fn run_episodes<F>(episodes: usize, workers: usize, run: F) -> anyhow::Result<Vec<EpisodeResult>>
where
    F: Fn(usize) -> anyhow::Result<EpisodeResult> + Sync,
{
    let next = std::sync::atomic::AtomicUsize::new(0);
    let failed = std::sync::atomic::AtomicBool::new(false);
    let results: std::sync::Mutex<Vec<Option<anyhow::Result<EpisodeResult>>>> =
        std::sync::Mutex::new((0..episodes).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..workers.clamp(1, episodes.max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= episodes || failed.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                let r = run(i);
                if r.is_err() {
                    failed.store(true, std::sync::atomic::Ordering::Relaxed);
                }
                results.lock().expect("no worker panics holding the lock")[i] = Some(r);
            });
        }
    });
    let results = results.into_inner().expect("no worker panicked");
    let mut out = Vec::with_capacity(episodes);
    for r in results.into_iter().flatten() {
        out.push(r?);
    }
    anyhow::ensure!(out.len() == episodes, "an episode did not run");
    Ok(out)
}

/// The median of `xs` (0 when empty).
fn median(mut xs: Vec<f64>) -> f64 {
    if xs.is_empty() {
        return 0.0;
    }
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// The cells each table needs, as `(method, variant, k)`.
fn plan(options: &EvalOptions) -> Vec<(Table, Method, Variant, usize)> {
    use ModelVariant::*;
    let verifier = |variant| Method::Verifier {
        variant,
        temperature: options.temperature,
        selection: options.selection,
        augment: options.augment,
        members: 1 + options.ensemble.len(),
    };
    let consensus = Method::Medoid {
        temperature: options.temperature,
    };
    let mut out = Vec::new();
    for table in &options.tables {
        match table {
            Table::Main => {
                out.push((*table, Method::Base, Variant::Nominal, 1));
                out.push((*table, consensus, Variant::Nominal, 8));
                out.push((*table, verifier(NoDepth), Variant::Nominal, 8));
                out.push((*table, verifier(Verispace), Variant::Nominal, 8));
            }
            Table::KScaling => {
                for &k in &options.ks {
                    out.push((*table, verifier(Verispace), Variant::Nominal, k));
                }
                for &k in &options.ks {
                    out.push((*table, consensus, Variant::Nominal, k));
                }
            }
            Table::Ablations => {
                for v in [Verispace, NoDepth, NoD3se, Fps, Voxel, NoSgar] {
                    out.push((*table, verifier(v), Variant::Nominal, 8));
                }
            }
            Table::Ood | Table::OodNoDepth => {
                for variant in Variant::ALL {
                    out.push((*table, Method::Base, variant, 1));
                    if *table == Table::OodNoDepth {
                        out.push((*table, consensus, variant, 8));
                        out.push((*table, verifier(NoDepth), variant, 8));
                    }
                    out.push((*table, verifier(Verispace), variant, 8));
                }
            }
        }
    }
    out
}

/// Everything an evaluation measured.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub cells: Vec<Cell>,
    /// Which `(method, variant, k)` each table shows.
    #[serde(skip)]
    tables: Vec<(Table, String, String, usize)>,
}

/// One cell to fill: its method, variant, `k` and task.
type CellKey = (Method, Variant, usize, Task);

/// The cell of `measured` (the `--reuse` files' cells) that stands for `key` at `episodes`
/// episodes per cell, if any.
fn find_reused(measured: &[Cell], episodes: usize, key: CellKey) -> Option<&Cell> {
    let (method, variant, k, task) = key;
    measured.iter().find(|c| {
        c.method == method.name()
            && c.task == task.slug()
            && c.variant == variant.slug()
            && c.k == k
            && c.episodes == episodes
    })
}

/// The cells of a run so far: those it has (measured or reused), then those of the cells
/// still to come that `measured` will supply.
fn with_pending(cells: &[Cell], rest: &[CellKey], measured: &[Cell], episodes: usize) -> Vec<Cell> {
    let pending = rest
        .iter()
        .filter_map(|&key| find_reused(measured, episodes, key).cloned());
    cells.iter().cloned().chain(pending).collect()
}

/// Writes `cells` to `path` as `--json` documents them, through a temporary file beside it, so
/// that an interruption never leaves half a file where the cells of earlier runs were.
fn write_cells(path: &Path, cells: &[Cell]) -> anyhow::Result<()> {
    let mut temporary = path.as_os_str().to_owned();
    temporary.push(".partial");
    let temporary = PathBuf::from(temporary);
    std::fs::write(&temporary, serde_json::to_string_pretty(cells)? + "\n")
        .with_context(|| format!("writing {}", temporary.display()))?;
    std::fs::rename(&temporary, path)
        .with_context(|| format!("renaming {} to {}", temporary.display(), path.display()))
}

/// The cells of the JSON files in `paths`, as `--json` wrote them.
fn read_cells(paths: &[PathBuf]) -> anyhow::Result<Vec<Cell>> {
    let mut cells = Vec::new();
    for path in paths {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("--reuse: reading {}", path.display()))?;
        let read: Vec<Cell> = serde_json::from_str(&text).with_context(|| {
            format!(
                "--reuse: {} is not a list of cells as `--json` writes them",
                path.display()
            )
        })?;
        cells.extend(read);
    }
    Ok(cells)
}

/// Runs every cell the tables need (each once, however many tables show it), except those
/// found in the `--reuse` files.
pub fn eval(options: &EvalOptions) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(options.episodes > 0, "--episodes must be at least 1");
    for (i, dir) in options.ensemble.iter().enumerate() {
        // A directory named twice would count its checkpoints twice in every mean.
        anyhow::ensure!(
            *dir != options.models && !options.ensemble[..i].contains(dir),
            "--ensemble: {} is named twice (counting --models)",
            dir.display()
        );
    }
    let device = Device::Cpu;
    let plan = plan(options);
    let mut distinct: Vec<(Method, Variant, usize)> = Vec::new();
    for (_, m, v, k) in &plan {
        if !distinct.contains(&(*m, *v, *k)) {
            distinct.push((*m, *v, *k));
        }
    }
    let measured = read_cells(&options.reuse)?;
    let reused = |method: Method, variant: Variant, k: usize, task: Task| {
        find_reused(&measured, options.episodes, (method, variant, k, task))
    };
    let to_run = |method: Method, variant: Variant, k: usize| {
        options
            .tasks
            .iter()
            .filter(|t| reused(method, variant, k, **t).is_none())
            .count()
    };
    let policy = verispace_nn::policy::load_checkpoint(&options.policy, &device)
        .with_context(|| format!("loading the base policy from {}", options.policy.display()))?;
    // Keyed by checkpoint directory: the methods of one variant share its model.
    let mut verifiers: BTreeMap<PathBuf, VeriSpace> = BTreeMap::new();
    for (method, variant, k) in &distinct {
        if to_run(*method, *variant, *k) == 0 {
            continue;
        }
        for dir in method.checkpoints(&options.models, &options.ensemble) {
            if verifiers.contains_key(&dir) {
                continue;
            }
            let model = checkpoint::load(&dir, &device).with_context(|| {
                format!(
                    "the {} verifier: train it with `verispace train --variant <variant> --out {}`",
                    method.name(),
                    dir.display()
                )
            })?;
            verifiers.insert(dir, model);
        }
    }
    let total: usize = distinct
        .iter()
        .map(|(m, v, k)| to_run(*m, *v, *k) * options.episodes)
        .sum();
    let bar = crate::progress::bar(total, options.progress, "episodes");
    let entries: Vec<CellKey> = distinct
        .iter()
        .flat_map(|&(m, v, k)| options.tasks.iter().map(move |&t| (m, v, k, t)))
        .collect();
    let mut cells = Vec::new();
    for (index, &(method, variant, k, task)) in entries.iter().enumerate() {
        if let Some(cell) = reused(method, variant, k, task) {
            tracing::info!(method = method.name(), task = %task, variant = variant.slug(), k, "cell reused");
            cells.push(cell.clone());
            continue;
        }
        bar.set_message(format!("{} k={k} {task} {}", method.name(), variant.slug()));
        let (selection, augmentation) = method.choice();
        // Loaded above: every method with a cell to run had all its checkpoints loaded.
        let members: Vec<&VeriSpace> = method
            .checkpoints(&options.models, &options.ensemble)
            .iter()
            .map(|dir| &verifiers[dir])
            .collect();
        let results = run_episodes(options.episodes, options.workers, |i| {
            let seed = EVAL_FIRST_SEED + i as u64;
            // One stream per episode, so no result depends on the other cells, the other
            // episodes or the number of workers.
            let mut rng = StdRng::seed_from_u64(episode_stream(k, seed));
            let decision = match method {
                Method::Base => Decision::Greedy,
                Method::Medoid { .. } => Decision::Medoid,
                Method::Verifier { .. } => Decision::Verified(Chooser {
                    verifiers: &members,
                    selector: selector(selection, policy.action_tokenizer().stats()),
                    augmentation: augmentation.as_ref(),
                }),
            };
            let r = run_episode(
                &EnvConfig::default(),
                &policy,
                decision,
                k,
                options.temperature,
                task,
                variant,
                seed,
                &mut rng,
            );
            bar.inc(1);
            r
        })?;
        let successes = results.iter().filter(|r| r.success).count();
        let times: Vec<f64> = results.into_iter().flat_map(|r| r.step_ms).collect();
        cells.push(Cell {
            method: method.name(),
            task: task.slug().into(),
            variant: variant.slug().into(),
            k,
            episodes: options.episodes,
            successes,
            success_rate: successes as f64 / options.episodes as f64,
            ci95: wilson(successes, options.episodes),
            p50_step_ms: median(times),
        });
        tracing::info!(method = method.name(), task = %task, variant = variant.slug(), k, successes, "cell");
        // An evaluation at 50 episodes runs for hours: the file is written after every
        // measured cell, so that an interrupted run keeps what it measured and, named in
        // `--reuse`, continues from there. The cells still to be taken from `--reuse` are
        // written too, since that file may be this one.
        if let Some(path) = &options.json {
            let so_far = with_pending(&cells, &entries[index + 1..], &measured, options.episodes);
            write_cells(path, &so_far)?;
        }
    }
    bar.finish_and_clear();
    let tables = plan
        .into_iter()
        .map(|(t, m, v, k)| (t, m.name(), v.slug().to_string(), k))
        .collect();
    let report = EvalReport { cells, tables };
    if let Some(path) = &options.json {
        write_cells(path, &report.cells)?;
    }
    if let Some(path) = &options.markdown {
        std::fs::write(path, report.markdown(&options.tasks))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &options.plot {
        crate::plot::k_scaling(&report.k_scaling(), path)?;
    }
    Ok(report)
}

/// Pooled over tasks: `(successes, episodes, p50 of the tasks' p50s)`.
fn pooled<'a>(cells: impl Iterator<Item = &'a Cell>) -> (usize, usize, f64) {
    let cells: Vec<&Cell> = cells.collect();
    (
        cells.iter().map(|c| c.successes).sum(),
        cells.iter().map(|c| c.episodes).sum(),
        median(cells.iter().map(|c| c.p50_step_ms).collect()),
    )
}

fn percent(successes: usize, n: usize) -> String {
    let [lo, hi] = wilson(successes, n);
    format!(
        "{:.0} % [{:.0}, {:.0}]",
        100.0 * successes as f64 / n.max(1) as f64,
        100.0 * lo,
        100.0 * hi
    )
}

/// One point of the k-scaling curve.
#[derive(Clone, Debug)]
pub struct ScalingPoint {
    pub k: usize,
    pub success_rate: f64,
    pub ci95: [f64; 2],
    pub p50_step_ms: f64,
}

impl EvalReport {
    fn find(&self, method: &str, variant: &str, k: usize) -> impl Iterator<Item = &Cell> {
        let (method, variant) = (method.to_string(), variant.to_string());
        self.cells
            .iter()
            .filter(move |c| c.method == method && c.variant == variant && c.k == k)
    }

    fn rows(&self, table: Table) -> Vec<(String, String, usize)> {
        self.tables
            .iter()
            .filter(|(t, ..)| *t == table)
            .map(|(_, m, v, k)| (m.clone(), v.clone(), *k))
            .collect()
    }

    /// The k-scaling table's curves, one per method in the table's order (VeriSpace's, then
    /// the medoid's): success pooled over tasks and step time for every k measured.
    pub fn k_scaling(&self) -> Vec<(String, Vec<ScalingPoint>)> {
        let mut curves: Vec<(String, Vec<ScalingPoint>)> = Vec::new();
        for (m, v, k) in self.rows(Table::KScaling) {
            let (s, n, ms) = pooled(self.find(&m, &v, k));
            let point = ScalingPoint {
                k,
                success_rate: s as f64 / n.max(1) as f64,
                ci95: wilson(s, n),
                p50_step_ms: ms,
            };
            match curves.iter_mut().find(|(name, _)| *name == m) {
                Some((_, points)) => points.push(point),
                None => curves.push((m, vec![point])),
            }
        }
        curves
    }

    /// The tables in Markdown: success with its 95 % interval, per task and pooled.
    pub fn markdown(&self, tasks: &[Task]) -> String {
        let mut out = String::new();
        let task_header = |first: &str| {
            let mut h = format!("| {first} |");
            let mut rule = "|---|".to_string();
            for t in tasks {
                h += &format!(" {} |", t.slug());
                rule += "---|";
            }
            format!("{h} average | p50 step |\n{rule}---|---|\n")
        };
        let row = |label: String, m: &str, v: &str, k: usize| {
            let mut line = format!("| {label} |");
            for t in tasks {
                let c = self.find(m, v, k).find(|c| c.task == t.slug());
                line += &match c {
                    Some(c) => format!(" {} |", percent(c.successes, c.episodes)),
                    None => " - |".into(),
                };
            }
            let (s, n, ms) = pooled(self.find(m, v, k));
            line + &format!(" {} | {ms:.0} ms |\n", percent(s, n))
        };
        for (table, title) in [
            (Table::Main, "Main table"),
            (
                Table::KScaling,
                "k-scaling (VeriSpace, and the samples' medoid without a verifier)",
            ),
            (Table::Ablations, "Ablations (k = 8)"),
            (Table::Ood, "Out of distribution"),
            (
                Table::OodNoDepth,
                "Out of distribution, with and without 3D input and without a verifier",
            ),
        ] {
            let rows = self.rows(table);
            if rows.is_empty() {
                continue;
            }
            out += &format!("### {title}\n\n");
            let per_variant = matches!(table, Table::Ood | Table::OodNoDepth);
            out += &task_header(if per_variant {
                "method, variant"
            } else {
                "method"
            });
            for (m, v, k) in rows {
                let label = if per_variant {
                    format!("{m} (k = {k}), {v}")
                } else {
                    format!("{m} (k = {k})")
                };
                out += &row(label, &m, &v, k);
            }
            out += "\n";
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_intervals_match_known_values() {
        // 10 of 20: [0.299, 0.701]; 0 of 10: [0, 0.278].
        let [lo, hi] = wilson(10, 20);
        assert!(
            (lo - 0.2993).abs() < 1e-3 && (hi - 0.7007).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3, "{hi}");
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
    }

    #[test]
    fn the_medoid_is_the_candidate_nearest_the_others_by_the_label_distance() {
        let stats = ActionStats {
            q01: [-0.03, -0.03, -0.03, -0.01, -0.01, -0.25, 0.0],
            q99: [0.03, 0.03, 0.03, 0.01, 0.01, 0.25, 1.0],
            mask: [true; 7],
        };
        let at = |x: f32, roll: f32, gripper: f32| Action([x, 0.0, 0.0, roll, 0.0, 0.0, gripper]);
        // Along x the middle sample is central. Its roll, a dimension the label leaves out,
        // would make the last sample the medoid if it counted.
        let candidates = [at(-0.02, 0.0, 1.0), at(0.0, 0.01, 1.0), at(0.01, 0.0, 1.0)];
        assert_eq!(medoid(&candidates, &stats), Some(1));
        let spread = selector(Selection::Consensus, &stats).distances_to_others(&candidates);
        assert!(spread[1] < spread[2] && spread[2] < spread[0], "{spread:?}");
        // A gripper command only one sample gives puts that sample far from the consensus.
        let split = [at(0.0, 0.0, 0.0), at(0.02, 0.0, 1.0), at(0.02, 0.0, 1.0)];
        assert_eq!(
            medoid(&split, &stats),
            Some(1),
            "ties go to the lower index"
        );
        assert_eq!(medoid(&[], &stats), None);
    }

    #[test]
    fn parallel_episodes_come_back_in_order_and_an_error_is_reported() {
        let ok = |i: usize| {
            Ok(EpisodeResult {
                success: i % 2 == 0,
                step_ms: vec![i as f64],
            })
        };
        let results = run_episodes(7, 3, ok).unwrap();
        let order: Vec<f64> = results.iter().map(|r| r.step_ms[0]).collect();
        assert_eq!(order, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let err = run_episodes(7, 3, |i| {
            anyhow::ensure!(i != 4, "episode {i} failed");
            ok(i)
        })
        .err()
        .expect("episode 4 fails");
        assert_eq!(err.to_string(), "episode 4 failed");
    }

    #[test]
    fn an_unfinished_run_writes_what_it_has_and_the_reused_cells_still_to_come() {
        let verispace = Method::Verifier {
            variant: ModelVariant::Verispace,
            temperature: 1.0,
            selection: Selection::Argmax,
            augment: 0,
            members: 1,
        };
        let cell = |k: usize, episodes: usize, successes: usize| Cell {
            method: verispace.name(),
            task: Task::Stack.slug().into(),
            variant: Variant::Nominal.slug().into(),
            k,
            episodes,
            successes,
            success_rate: successes as f64 / episodes as f64,
            ci95: wilson(successes, episodes),
            p50_step_ms: 1.0,
        };
        let key = |k| (verispace, Variant::Nominal, k, Task::Stack);
        // The file to reuse has k = 1 and k = 2 at 50 episodes, and k = 8 at 10 only.
        let measured = [cell(1, 50, 10), cell(2, 50, 12), cell(8, 10, 3)];
        // After measuring k = 4, the plan still has k = 1, 2 (reused), 8 and 16 (to run).
        let so_far = with_pending(
            &[cell(4, 50, 14)],
            &[key(1), key(2), key(8), key(16)],
            &measured,
            50,
        );
        let ks: Vec<(usize, usize)> = so_far.iter().map(|c| (c.k, c.successes)).collect();
        assert_eq!(ks, [(4, 14), (1, 10), (2, 12)]);

        let dir = std::env::temp_dir().join(format!("verispace-eval-cells-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cells.json");
        write_cells(&path, &so_far).unwrap();
        assert_eq!(read_cells(&[path.clone()]).unwrap(), so_far);
        assert!(!dir.join("cells.json.partial").exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn each_cell_is_planned_once_per_table_and_methods_have_checkpoints() {
        let options = EvalOptions {
            episodes: 1,
            tables: vec![
                Table::Main,
                Table::KScaling,
                Table::Ablations,
                Table::Ood,
                Table::OodNoDepth,
            ],
            tasks: Task::ALL.to_vec(),
            policy: "p".into(),
            models: "models".into(),
            ensemble: Vec::new(),
            temperature: 1.0,
            selection: Selection::Argmax,
            augment: 0,
            ks: vec![1, 2, 4, 8, 16, 32],
            workers: 1,
            json: None,
            markdown: None,
            plot: None,
            reuse: Vec::new(),
            progress: false,
        };
        let plan = plan(&options);
        assert_eq!(
            plan.len(),
            4 + 2 * 6 + 6 + 2 * Variant::ALL.len() + 4 * Variant::ALL.len()
        );
        let medoid = Method::Medoid { temperature: 1.0 };
        assert!(plan
            .iter()
            .any(|(t, m, _, k)| *t == Table::Main && *m == medoid && *k == 8));
        assert_eq!(medoid.name(), "medoid");
        assert_eq!(
            Method::Medoid { temperature: 0.5 }.name(),
            "medoid+temperature-0.5"
        );
        assert!(medoid.checkpoints(Path::new("m"), &["a".into()]).is_empty());
        assert!(plan
            .iter()
            .any(|(t, m, _, k)| *t == Table::Main && *m == Method::Base && *k == 1));
        let no_depth = |selection| Method::Verifier {
            variant: ModelVariant::NoDepth,
            temperature: 1.0,
            selection,
            augment: 0,
            members: 1,
        };
        // Only the table that asks for it runs RGB alone out of distribution.
        for variant in Variant::ALL {
            let tables_with_no_depth: Vec<Table> = plan
                .iter()
                .filter(|(_, m, v, k)| {
                    *m == no_depth(Selection::Argmax) && *v == variant && *k == 8
                })
                .map(|(t, ..)| *t)
                .collect();
            let expected: &[Table] = if variant == Variant::Nominal {
                &[Table::Main, Table::Ablations, Table::OodNoDepth]
            } else {
                &[Table::OodNoDepth]
            };
            assert_eq!(tables_with_no_depth, expected, "{variant:?}");
        }
        assert_eq!(
            no_depth(Selection::GripperMajority).checkpoint(Path::new("models")),
            Some(PathBuf::from("models/verispace-no-depth"))
        );
        assert_eq!(no_depth(Selection::Argmax).name(), "robomonkey");
        assert_eq!(
            no_depth(Selection::GripperMajority).name(),
            "robomonkey+gripper-majority"
        );
        assert_eq!(
            no_depth(Selection::Consensus).name(),
            "robomonkey+consensus"
        );
        let augmented = Method::Verifier {
            variant: ModelVariant::Verispace,
            temperature: 1.0,
            selection: Selection::GripperMajority,
            augment: 5,
            members: 1,
        };
        assert_eq!(augmented.name(), "verispace+augmented-5+gripper-majority");
        let cooler = Method::Verifier {
            variant: ModelVariant::Verispace,
            temperature: 0.5,
            selection: Selection::GripperMajority,
            augment: 5,
            members: 1,
        };
        assert_eq!(
            cooler.name(),
            "verispace+temperature-0.5+augmented-5+gripper-majority"
        );
        let (selection, augmentation) = augmented.choice();
        assert_eq!(selection, Selection::GripperMajority);
        assert_eq!(augmentation.map(|a| a.initial_samples), Some(5));
        assert!(Method::Base.choice().1.is_none());
        assert_eq!(
            augmented.checkpoint(Path::new("models")),
            Some(PathBuf::from("models/verispace"))
        );
        assert_eq!(Method::Base.checkpoint(Path::new("m")), None);
        let ensemble = Method::Verifier {
            variant: ModelVariant::NoDepth,
            temperature: 1.0,
            selection: Selection::Argmax,
            augment: 0,
            members: 3,
        };
        assert_eq!(ensemble.name(), "robomonkey+ensemble-3");
        assert_eq!(
            ensemble.checkpoints(Path::new("m"), &["a".into(), "b".into()]),
            ["m", "a", "b"].map(|d| Path::new(d).join("verispace-no-depth"))
        );
        assert!(Method::Base
            .checkpoints(Path::new("m"), &["a".into()])
            .is_empty());
    }
}
