//! `verispace demo`: the whole system on this machine, the README's first command.
//!
//! It starts a zenoh router, the sampler serving the shipped base policy, verifier replicas
//! serving the shipped VeriSpace checkpoint, the coordinator (its `/metrics` on a fixed,
//! printed address) and the simulated robot, each process of the fabric its own OS process as
//! in a deployment. The robot then runs the same seeded episodes of every task twice: first
//! with the coordinator asking for one greedy candidate (`k = 1`, temperature 0: the base
//! policy alone, through the same fabric), then with `k` candidates at temperature 1 ranked by
//! the verifier. By default the VeriSpace run uses the configuration that measured best in
//! `verispace eval` with the served verifier: raw policy samples chosen by the `consensus`
//! rule (the score and the samples' agreement together), as `deploy/coordinator.toml` does.
//! It prints each task's success for both, the robot-side step latency and how the
//! coordinator answered the steps, and stops every process with SIGTERM when it finishes or
//! on Ctrl-C.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use tokio_util::sync::CancellationToken;
use verispace_common::action::ACTION_DIM;
use verispace_common::net::ZenohSettings;
use verispace_common::selection::Selection;
use verispace_coordinator::metrics::STEP_OUTCOMES;
use verispace_sim::{Task, Variant};

use crate::launch::{self, free_http_addr, http_get, metric, workspace_bin, Router, Spawned};

/// How long a process may take to become ready.
const START: Duration = Duration::from_secs(120);
/// How long a process may take to exit after SIGTERM.
const STOP: Duration = Duration::from_secs(10);

/// The `verispace demo` flags.
#[derive(Clone, Debug, clap::Args)]
pub struct DemoOptions {
    /// Episodes per task for each of the two runs (base, VeriSpace).
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
    /// Tasks, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "carrot,eggplant,stack,spoon"
    )]
    pub tasks: Vec<Task>,
    /// The base policy checkpoint the sampler serves.
    #[arg(long, default_value = verispace_sampler::native::DEFAULT_CHECKPOINT)]
    pub policy: PathBuf,
    /// The VeriSpace checkpoint the replicas serve (`verispace/` of the served set,
    /// [`crate::eval::SERVED_VERIFIERS`]).
    #[arg(long, default_value = "models/verifiers-policy-lead/verispace")]
    pub verifier: PathBuf,
    /// Verifier replicas to start.
    #[arg(long, default_value_t = 2)]
    pub replicas: usize,
    /// Candidates per step in the VeriSpace run.
    #[arg(long, default_value_t = 8)]
    pub k: u32,
    /// The sampler's Gaussian augmentation (RoboMonkey's): this many samples from the policy,
    /// the rest of the `k` drawn from their per-dimension Gaussian with the gripper by their
    /// majority, and the first sample executed unscored when they all agree. 0 samples all `k`
    /// from the policy. The base run is the same either way: its greedy samples agree, so the
    /// sampler answers with the policy's one action.
    #[arg(long, default_value_t = 0)]
    pub augment: usize,
    /// How the coordinator picks from the scores in the VeriSpace run: `argmax`,
    /// `gripper-majority` (the highest score among the candidates with the most common gripper
    /// command) or `consensus` (the score and the samples' agreement weighed together, with the
    /// base policy checkpoint's action ranges).
    #[arg(long, default_value = "consensus")]
    pub selection: Selection,
    /// Where the coordinator serves `/metrics`, `/health` and `/ready`.
    #[arg(long, default_value = "127.0.0.1:9100")]
    pub metrics: SocketAddr,
}

/// One run's outcome per task.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunResult {
    /// Task slug to (successes, episodes).
    pub per_task: std::collections::BTreeMap<String, (usize, usize)>,
    /// Median robot-side round trip of a step, milliseconds.
    pub p50_step_ms: f64,
    pub steps: usize,
    /// The coordinator's steps by outcome (`verispace_steps_total`): verified, skipped (the
    /// sampler's samples agreed), degraded, fallback. They include the readiness probe the
    /// robot publishes before its first episode, answered but not stepped.
    pub outcomes: std::collections::BTreeMap<String, u64>,
}

/// Both runs.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DemoReport {
    pub base: RunResult,
    pub verispace: RunResult,
    pub k: u32,
    pub replicas: usize,
    pub augment: usize,
    pub selection: Selection,
}

fn set(args: &mut Vec<String>, value: String) {
    args.push("--set".into());
    args.push(value);
}

/// The fabric's processes, stopped with SIGTERM (then SIGKILL) when dropped.
struct Processes(Vec<Spawned>);

impl Processes {
    fn stop(&mut self) {
        for p in self.0.iter_mut().rev() {
            p.terminate(STOP);
        }
        self.0.clear();
    }
}

impl Drop for Processes {
    fn drop(&mut self) {
        self.stop();
    }
}

async fn start(
    name: &str,
    bin: &str,
    args: Vec<String>,
    http: SocketAddr,
) -> anyhow::Result<Spawned> {
    let mut p = Spawned::start(name, &workspace_bin(bin), &args, http);
    launch::wait_ready(&mut p, START)
        .await
        .map_err(anyhow::Error::msg)?;
    println!(
        "  {name} ready (pid {}, http://{http})",
        p.pid().unwrap_or(0)
    );
    Ok(p)
}

fn coordinator_args(
    router: &Router,
    options: &DemoOptions,
    k: u32,
    temperature: f32,
    selection: Selection,
    action_ranges: [f32; ACTION_DIM],
) -> Vec<String> {
    let mut args = router.overrides();
    set(&mut args, format!(r#"http_addr="{}""#, options.metrics));
    set(&mut args, format!("k={k}"));
    set(&mut args, format!("temperature={temperature}"));
    set(&mut args, format!(r#"selection="{selection}""#));
    // The consensus rule measures the samples' distances in the served policy's ranges; the
    // other rules have no use for them.
    if selection == Selection::Consensus {
        set(&mut args, format!("action_ranges={action_ranges:?}"));
    }
    // The tiny models on a CPU: generous, so a slow step is measured rather than replaced by
    // the fallback.
    set(&mut args, "step_deadline_ms=5000".into());
    set(&mut args, "sample_timeout_ms=4000".into());
    args
}

async fn run_robot(
    router: &Router,
    options: &DemoOptions,
    shutdown: &CancellationToken,
) -> anyhow::Result<RunResult> {
    let config = verispace_sim::Config {
        robot: "sim-0".into(),
        zenoh: ZenohSettings {
            mode: Some("peer".into()),
            connect: vec![router.endpoint.clone()],
            listen: vec!["tcp/127.0.0.1:0".into()],
            multicast_scouting: Some(false),
            ..ZenohSettings::default()
        },
        tasks: options.tasks.clone(),
        episodes: options.episodes,
        variant: Variant::Nominal,
        action_timeout_ms: 10_000,
        ..verispace_sim::Config::default()
    };
    let summary = verispace_sim::run(config, shutdown.clone()).await?;
    let mut times: Vec<f32> = summary
        .episodes
        .iter()
        .flat_map(|e| e.step_ms.iter().copied())
        .collect();
    times.sort_by(f32::total_cmp);
    Ok(RunResult {
        per_task: summary.per_task,
        p50_step_ms: times.get(times.len() / 2).copied().unwrap_or(0.0) as f64,
        steps: times.len(),
        outcomes: Default::default(),
    })
}

/// Runs the demo; `shutdown` (Ctrl-C) stops it early, and every process either way.
pub async fn demo(
    options: &DemoOptions,
    shutdown: CancellationToken,
) -> anyhow::Result<DemoReport> {
    for (what, dir) in [
        ("base policy", &options.policy),
        ("VeriSpace", &options.verifier),
    ] {
        anyhow::ensure!(
            dir.join("config.json").is_file(),
            "no {what} checkpoint in {} (see the README for the command that trains it)",
            dir.display()
        );
    }
    anyhow::ensure!(options.replicas >= 1, "--replicas must be at least 1");
    let action_ranges = verispace_nn::policy::read_checkpoint_config(&options.policy)?
        .action_stats
        .ranges();
    println!("starting the fabric");
    let router = Router::start().await;
    println!("  zenoh router on {}", router.endpoint);
    let mut procs = Processes(Vec::new());

    let http = free_http_addr();
    let mut args = router.overrides();
    set(&mut args, format!(r#"http_addr="{http}""#));
    set(&mut args, r#"id="sampler-0""#.into());
    set(&mut args, r#"policy.backend="native""#.into());
    set(
        &mut args,
        format!(r#"policy.native.checkpoint="{}""#, options.policy.display()),
    );
    if options.augment > 0 {
        set(
            &mut args,
            format!("augmentation.initial_samples={}", options.augment),
        );
    }
    procs
        .0
        .push(start("sampler", "verispace-sampler", args, http).await?);
    for r in 0..options.replicas {
        let http = free_http_addr();
        let mut args = router.overrides();
        set(&mut args, format!(r#"http_addr="{http}""#));
        set(&mut args, format!(r#"id="replica-{r}""#));
        set(
            &mut args,
            format!(r#"checkpoint="{}""#, options.verifier.display()),
        );
        procs
            .0
            .push(start(&format!("replica-{r}"), "verispace-verifier", args, http).await?);
    }

    let mut results = Vec::new();
    for (label, k, temperature, selection) in [
        ("base (k = 1, greedy)", 1, 0.0, Selection::Argmax),
        ("VeriSpace", options.k, 1.0, options.selection),
    ] {
        let name = format!("coordinator (k = {k})");
        let coordinator = start(
            &name,
            "verispace-coordinator",
            coordinator_args(&router, options, k, temperature, selection, action_ranges),
            options.metrics,
        )
        .await?;
        procs.0.push(coordinator);
        println!(
            "running {label}: {} episodes per task; metrics at http://{}/metrics",
            options.episodes, options.metrics
        );
        let mut result = tokio::select! {
            r = run_robot(&router, options, &shutdown) => r.context("the simulated robot")?,
            _ = shutdown.cancelled() => {
                println!("interrupted; stopping every process");
                procs.stop();
                anyhow::bail!("interrupted");
            }
        };
        if shutdown.is_cancelled() {
            procs.stop();
            anyhow::bail!("interrupted");
        }
        let (_, text) = http_get(options.metrics, "/metrics")
            .await
            .context("the coordinator's /metrics did not answer")?;
        for outcome in STEP_OUTCOMES {
            let steps = metric(&text, "verispace_steps_total", &[("outcome", outcome)])
                .with_context(|| format!("no verispace_steps_total{{outcome={outcome:?}}}"))?;
            result.outcomes.insert(outcome.into(), steps as u64);
        }
        // The next run gets a coordinator of its own.
        if let Some(mut c) = procs.0.pop() {
            c.terminate(STOP);
        }
        results.push(result);
    }
    procs.stop();
    let verispace = results.pop().expect("two runs");
    let base = results.pop().expect("two runs");
    Ok(DemoReport {
        base,
        verispace,
        k: options.k,
        replicas: options.replicas,
        augment: options.augment,
        selection: options.selection,
    })
}

impl DemoReport {
    /// The results as a Markdown table.
    pub fn table(&self) -> String {
        let augmentation = match self.augment {
            0 => String::new(),
            n => format!(", augmented from {n} samples"),
        };
        let mut out = format!(
            "| task | base (k = 1) | VeriSpace (k = {}, {} replicas{augmentation}, {}) |\n|---|---|---|\n",
            self.k, self.replicas, self.selection
        );
        let cell = |r: &RunResult, task: &str| match r.per_task.get(task) {
            Some((s, n)) => format!("{s}/{n}"),
            None => "-".into(),
        };
        let total = |r: &RunResult| {
            let (s, n) = r
                .per_task
                .values()
                .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
            format!("{s}/{n} ({:.0} %)", 100.0 * s as f64 / n.max(1) as f64)
        };
        for task in self.base.per_task.keys() {
            out += &format!(
                "| {task} | {} | {} |\n",
                cell(&self.base, task),
                cell(&self.verispace, task)
            );
        }
        out += &format!(
            "| all | {} | {} |\n",
            total(&self.base),
            total(&self.verispace)
        );
        out += &format!(
            "| p50 step (robot round trip) | {:.0} ms | {:.0} ms |\n",
            self.base.p50_step_ms, self.verispace.p50_step_ms
        );
        let outcomes = |r: &RunResult| {
            STEP_OUTCOMES
                .map(|o| r.outcomes.get(o).copied().unwrap_or(0).to_string())
                .join(" / ")
        };
        out += &format!(
            "| steps {} | {} | {} |\n",
            STEP_OUTCOMES.join(" / "),
            outcomes(&self.base),
            outcomes(&self.verispace)
        );
        out
    }
}
