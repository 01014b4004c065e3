//! The embedded tabletop robot.
//!
//! - [`task`]: the four SimplerEnv-WidowX tasks and the out-of-distribution variants.
//! - [`objects`]: the object catalogue; every part is a collider and a renderable surface.
//! - [`world`]: rapier physics, the position-controlled gripper and the grasp rule.
//! - [`render`]: the pinhole camera and the ray-casting RGB-D renderer.
//! - [`expert`]: the scripted expert on privileged state.
//! - [`env`]: one episode, and the observation messages a robot publishes.
//! - [`annotate`]: reasoning annotations (SGAR's three steps) from the privileged state.

pub mod annotate;
pub mod env;
pub mod expert;
pub mod objects;
pub mod render;
pub mod task;
pub mod world;

pub use env::{EnvConfig, Episode, PrivilegedState};
pub use task::{Task, Variant};
pub mod robot;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};
use verispace_common::net::ZenohSettings;

use robot::{EpisodeOutcome, FabricRobot, RobotError};

/// The simulated robot's configuration, as `verispace-sim` reads it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// The robot's id; part of its key expressions.
    pub robot: String,
    /// How to join the zenoh network.
    pub zenoh: ZenohSettings,
    /// Tasks to run, in order.
    pub tasks: Vec<Task>,
    /// Episodes per task.
    pub episodes: usize,
    /// Seed of each task's first episode; episode `i` uses `first_seed + i`. The default keeps
    /// clear of the seeds `verispace collect` uses for training data (from 0).
    pub first_seed: u64,
    /// The out-of-distribution variant, or `nominal`.
    pub variant: Variant,
    /// How long to wait for each step's action, in ms.
    pub action_timeout_ms: u64,
    /// How long the first step may wait for the fabric to come up, in ms; it republishes its
    /// observation every `action_timeout_ms` until then.
    pub startup_timeout_ms: u64,
    /// Camera, physics and grasping.
    pub env: EnvConfig,
    /// Where to write the per-episode outcomes as JSON, if anywhere.
    pub report: Option<PathBuf>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: "sim-0".into(),
            zenoh: ZenohSettings::default(),
            tasks: Task::ALL.to_vec(),
            episodes: 4,
            first_seed: 1_000_000,
            variant: Variant::Nominal,
            action_timeout_ms: 5_000,
            startup_timeout_ms: 60_000,
            env: EnvConfig::default(),
            report: None,
        }
    }
}

/// Why the simulated robot stopped early.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Net(#[from] verispace_common::net::NetError),
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error("writing the report {path}: {source}")]
    Report {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Success per task over a run.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: Vec<EpisodeOutcome>,
    /// Task slug to (successes, episodes).
    pub per_task: BTreeMap<String, (usize, usize)>,
}

impl Summary {
    fn add(&mut self, outcome: EpisodeOutcome) {
        let entry = self.per_task.entry(outcome.task.slug().into()).or_default();
        entry.0 += outcome.success as usize;
        entry.1 += 1;
        self.episodes.push(outcome);
    }
}

/// Runs the configured episodes against the fabric until they are done or `shutdown` fires.
pub async fn run(config: Config, shutdown: CancellationToken) -> Result<Summary, SimError> {
    let session = config.zenoh.open().await?;
    let robot = FabricRobot::connect(&session, &config.robot).await?;
    let timeout = Duration::from_millis(config.action_timeout_ms);
    let mut summary = Summary::default();
    let mut first = true;
    'tasks: for task in &config.tasks {
        for i in 0..config.episodes {
            let seed = config.first_seed + i as u64;
            let episode = Episode::new(*task, config.variant, seed, &config.env);
            if first {
                wait_for_fabric(&robot, &episode, &config, &shutdown).await?;
                first = false;
            }
            let outcome = tokio::select! {
                o = robot::run_episode(&robot, episode, timeout) => o?,
                _ = shutdown.cancelled() => break 'tasks,
            };
            info!(task = %task, seed, success = outcome.success, steps = outcome.steps, "episode done");
            summary.add(outcome);
        }
    }
    if let Some(path) = &config.report {
        let json = serde_json::to_string_pretty(&summary).expect("summary serialises");
        std::fs::write(path, json).map_err(|source| SimError::Report {
            path: path.clone(),
            source,
        })?;
    }
    session.close().await.ok();
    Ok(summary)
}

/// Publishes the first observation until the fabric answers it (without stepping the
/// episode), so that a robot started together with the fabric does not fail its first step.
async fn wait_for_fabric(
    robot: &FabricRobot,
    episode: &Episode,
    config: &Config,
    shutdown: &CancellationToken,
) -> Result<(), SimError> {
    let started = Instant::now();
    let timeout = Duration::from_millis(config.action_timeout_ms);
    loop {
        let attempt = tokio::select! {
            r = robot.step(episode, timeout) => r,
            _ = shutdown.cancelled() => return Ok(()),
        };
        match attempt {
            Ok(_) => return Ok(()),
            Err(RobotError::Timeout { .. })
                if started.elapsed() < Duration::from_millis(config.startup_timeout_ms) =>
            {
                warn!(robot = %robot.id(), "no answer from the fabric yet; retrying");
            }
            Err(e) => return Err(e.into()),
        }
    }
}
