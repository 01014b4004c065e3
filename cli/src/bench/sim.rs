//! The simulator's speed, the scripted expert's success and the base policy's.
//!
//! Rendering and physics are timed separately on this thread (the renderer is
//! single-threaded, so this is "one core"). The expert runs every task over the given seeds
//! under the nominal variant, the way `verispace collect` runs it. The base policy runs
//! greedily (temperature 0, one sample per step) in-process on evaluation seeds, which
//! `verispace collect` never uses, or on validation seeds, for choosing among checkpoints
//! without looking at the evaluation.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::Serialize;
use verispace_nn::policy::BasePolicy;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

/// First seed of the base policy's evaluation episodes (the robot's default too).
pub const EVAL_FIRST_SEED: u64 = 1_000_000;

/// First seed of held-out validation episodes: `deploy/reproduce-policy.sh` keeps the
/// checkpoint that succeeds most often on these, so that the evaluation seeds judge it
/// unseen. No training command uses seeds this high by default.
pub const VALIDATION_FIRST_SEED: u64 = 500_000;

/// What `verispace bench sim` measures.
#[derive(Clone, Debug, Serialize)]
pub struct SimReport {
    pub width: usize,
    pub height: usize,
    /// RGB-D frames rendered per second on one core.
    pub render_fps: f64,
    /// Physics steps (10 ms each by default) simulated per second on one core, gripper,
    /// grasping and collision checks included.
    pub physics_steps_per_s: f64,
    /// Control steps per second of the whole loop (render, expert, physics).
    pub control_steps_per_s: f64,
    /// Episodes per task behind `expert_success`.
    pub expert_episodes: usize,
    /// The expert's success rate per task.
    pub expert_success: BTreeMap<String, f64>,
    /// Episodes per task behind `base_greedy_success`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_episodes: Option<usize>,
    /// The first seed of those episodes; each task runs the seeds from it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_first_seed: Option<u64>,
    /// The base policy's greedy success rate per task, when a policy checkpoint was given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_greedy_success: Option<BTreeMap<String, f64>>,
    /// Its mean over the tasks, the figure the base policy's target band is stated in.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_greedy_average: Option<f64>,
}

impl SimReport {
    /// Adds the base policy's greedy success per task over `episodes` seeds from `first_seed`.
    pub fn set_base(&mut self, episodes: usize, first_seed: u64, success: BTreeMap<String, f64>) {
        self.base_greedy_average =
            Some(success.values().sum::<f64>() / success.len().max(1) as f64);
        self.base_episodes = Some(episodes);
        self.base_first_seed = Some(first_seed);
        self.base_greedy_success = Some(success);
    }
}

/// The success rate per task of `policy` acting greedily, over `episodes` seeds per task from
/// `first_seed` ([`EVAL_FIRST_SEED`] for the evaluation).
pub fn policy_success(
    policy: &BasePolicy,
    episodes: usize,
    first_seed: u64,
    config: &EnvConfig,
    mut on_episode: impl FnMut(Task, u64, bool),
) -> anyhow::Result<BTreeMap<String, f64>> {
    let mut rng = StdRng::seed_from_u64(0);
    let mut out = BTreeMap::new();
    for task in Task::ALL {
        let mut successes = 0;
        for i in 0..episodes as u64 {
            let seed = first_seed + i;
            let success = crate::eval::run_episode(
                config,
                policy,
                crate::eval::Decision::Greedy,
                1,
                0.0,
                task,
                Variant::Nominal,
                seed,
                &mut rng,
            )?
            .success;
            successes += success as usize;
            on_episode(task, seed, success);
        }
        out.insert(
            task.slug().to_string(),
            successes as f64 / episodes.max(1) as f64,
        );
    }
    Ok(out)
}

/// Runs the benchmark with `episodes` expert episodes per task (seeds 0..episodes).
pub fn run(episodes: usize, config: &EnvConfig) -> SimReport {
    let mut render_time = Duration::ZERO;
    let mut frames = 0usize;
    let mut physics_time = Duration::ZERO;
    let mut physics_steps = 0u64;
    let mut control_steps = 0usize;
    let loop_started = Instant::now();
    let mut expert_success = BTreeMap::new();
    for task in Task::ALL {
        let mut successes = 0;
        for seed in 0..episodes as u64 {
            let mut episode = Episode::new(task, Variant::Nominal, seed, config);
            let steps_before = episode.world().physics_steps();
            while !episode.done() {
                let t = Instant::now();
                std::hint::black_box(episode.render());
                render_time += t.elapsed();
                frames += 1;
                let action = expert::act(episode.world());
                let t = Instant::now();
                episode.step(&action);
                physics_time += t.elapsed();
                control_steps += 1;
            }
            physics_steps += episode.world().physics_steps() - steps_before;
            successes += episode.success() as usize;
        }
        expert_success.insert(
            task.slug().to_string(),
            successes as f64 / episodes.max(1) as f64,
        );
    }
    SimReport {
        width: config.camera.width,
        height: config.camera.height,
        render_fps: frames as f64 / render_time.as_secs_f64(),
        physics_steps_per_s: physics_steps as f64 / physics_time.as_secs_f64(),
        control_steps_per_s: control_steps as f64 / loop_started.elapsed().as_secs_f64(),
        expert_episodes: episodes,
        expert_success,
        base_episodes: None,
        base_first_seed: None,
        base_greedy_success: None,
        base_greedy_average: None,
    }
}
