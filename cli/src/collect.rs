//! `verispace collect`: scripted-expert demonstrations in the robomimic/LIBERO HDF5 layout.
//!
//! One file per task, `<out>/<task>.hdf5`. Each demonstration runs the expert from a seeded
//! layout and stops a few steps after the first success (the back-off that follows the
//! release), as LIBERO's demonstrations end at success; failed episodes are kept out, so every
//! demonstration shows the task done.
//!
//! With `noise` above zero the robot executes the expert's action plus Gaussian noise while the
//! file records the expert's own action (DART-style noise injection): the demonstrations then
//! also show how to recover from the small errors a learned policy makes, which behaviour
//! cloning otherwise never sees.
//!
//! With a [`Dagger`] driver (`--dagger-policy`), each step executes, with the given
//! probability, the learned policy's action (greedy, or sampled at `--dagger-temperature`)
//! instead of the expert's, and the file still records the expert's action (DAgger, Ross et
//! al. 2011): the data then covers the states the policy itself drifts into, which is where a
//! behaviour-cloned policy fails. Such episodes are kept whether or not they succeed, since
//! every label is the expert's; `meta.success` says which did. With a [`Chooser`] the policy's
//! action on those steps is instead a verifier's pick among `k` samples, so that the data
//! covers the states that verifier drives into (`verispace train --dagger-verifier`, to train
//! the next verifier on the current one's states).

use std::path::PathBuf;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use verispace_common::selection::{Selection, Selector};
use verispace_common::Action;
use verispace_dataset::{Demo, Writer};
use verispace_nn::policy::BasePolicy;
use verispace_sim::render::Frame;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};
use verispace_verifier::model::verispace::VeriSpace;

/// Steps kept after the first success.
pub const STEPS_AFTER_SUCCESS: usize = 3;

/// What to collect.
#[derive(Debug)]
pub struct CollectOptions {
    pub tasks: Vec<Task>,
    /// Successful demonstrations per task.
    pub episodes: usize,
    /// Seed of each task's first episode; seeds then count up.
    pub first_seed: u64,
    pub out_dir: PathBuf,
    /// Standard deviation of the noise added to the executed translation, metres per axis
    /// (the yaw gets four times as much in radians); 0 executes the expert's actions exactly.
    pub noise: f32,
    pub env: EnvConfig,
    /// Let a learned policy drive some of the steps (DAgger), if given.
    pub dagger: Option<Dagger>,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

/// A learned policy that drives the robot on a share of the steps while the expert labels
/// them.
pub struct Dagger {
    pub policy: BasePolicy,
    /// Probability that a step executes the policy's action (0..=1).
    pub share: f32,
    /// Temperature of that action: 0 is the greedy one; the evaluation's sampling
    /// temperature puts the replay in the states a verifier that picks among such samples
    /// drives into.
    pub temperature: f32,
    /// A verifier that picks the executed action among the policy's samples, if given.
    pub chooser: Option<Chooser>,
}

/// A verifier choosing among `k` of the policy's samples at the [`Dagger`]'s temperature.
pub struct Chooser {
    pub verifier: VeriSpace,
    pub k: usize,
}

impl std::fmt::Debug for Dagger {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dagger")
            .field("share", &self.share)
            .field("temperature", &self.temperature)
            .field("chooser_k", &self.chooser.as_ref().map(|c| c.k))
            .finish()
    }
}

/// Refuses a `--dagger-temperature` that the fabric would refuse as a sampling temperature.
pub fn check_dagger_temperature(temperature: f32) -> anyhow::Result<()> {
    verispace_common::validate::check_temperature(temperature, &verispace_common::Limits::default())
        .map_err(|e| anyhow::anyhow!("--dagger-temperature: {e}"))
}

/// What a collection wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CollectSummary {
    pub files: Vec<PathBuf>,
    pub demos: usize,
    pub steps: usize,
    /// Expert episodes that failed and were left out.
    pub failed_episodes: usize,
}

/// Runs the expert and writes the demonstrations.
pub fn collect(options: &CollectOptions) -> anyhow::Result<CollectSummary> {
    let bar = crate::progress::bar(
        options.tasks.len() * options.episodes,
        options.progress,
        "demos",
    );
    let mut summary = CollectSummary {
        files: vec![],
        demos: 0,
        steps: 0,
        failed_episodes: 0,
    };
    for task in &options.tasks {
        let path = options.out_dir.join(format!("{}.hdf5", task.slug()));
        let env_args = serde_json::json!({
            "env_name": "verispace-sim",
            "task": task.slug(),
            "instruction": task.instruction(),
            "env": options.env,
            "noise": options.noise,
            "dagger_share": options.dagger.as_ref().map(|d| d.share),
            "dagger_temperature": options.dagger.as_ref().map(|d| d.temperature),
        });
        let mut writer = Writer::create(&path, &env_args)?;
        let mut seed = options.first_seed;
        let mut written = 0;
        while written < options.episodes {
            bar.set_message(format!("{task} seed {seed}"));
            match demonstrate(
                *task,
                seed,
                options.noise,
                options.dagger.as_ref(),
                &options.env,
            )? {
                Some(demo) => {
                    summary.steps += demo.len();
                    writer.add(&demo)?;
                    written += 1;
                    bar.inc(1);
                }
                None => summary.failed_episodes += 1,
            }
            seed += 1;
            // The expert succeeds nearly always; a run of failures means something is broken.
            if summary.failed_episodes > options.episodes.max(10) {
                anyhow::bail!(
                    "the expert failed {} episodes of {task}",
                    summary.failed_episodes
                );
            }
        }
        summary.demos += written;
        summary.files.push(writer.finish()?);
    }
    bar.finish_with_message("done");
    Ok(summary)
}

/// Runs the expert on `task` from `seed`, executing its actions with `noise`, or on a share of
/// the steps the `dagger` policy's (see the module documentation), and calls `visit` at every
/// step with the episode before the step, its frame and the expert's action. The rollout
/// stops [`STEPS_AFTER_SUCCESS`] steps after the first success or at the episode limit;
/// returns whether it ended in success.
pub fn run_expert(
    task: Task,
    seed: u64,
    noise: f32,
    dagger: Option<&Dagger>,
    env: &EnvConfig,
    mut visit: impl FnMut(&Episode, &Frame, &Action),
) -> anyhow::Result<bool> {
    let mut episode = Episode::new(task, Variant::Nominal, seed, env);
    let mut rng = StdRng::seed_from_u64(seed ^ 0xDA27);
    let unit = Normal::new(0.0f32, 1.0).expect("unit normal");
    let mut first_success = None;
    let mut t = 0;
    while !episode.done() {
        let frame = episode.render();
        let action = expert::act(episode.world());
        visit(&episode, &frame, &action);
        let mut executed = action;
        if let Some(dagger) = dagger.filter(|d| rng.random::<f32>() < d.share) {
            let input =
                dagger
                    .policy
                    .input(&frame.rgb, frame.width, frame.height, task.instruction())?;
            executed = match &dagger.chooser {
                Some(chooser) => {
                    let candidates =
                        dagger
                            .policy
                            .sample(&input, chooser.k, dagger.temperature, &mut rng)?;
                    let observation = episode.observation("dagger", &frame, 0);
                    crate::eval::verifier_choice(
                        &[&chooser.verifier],
                        &Selector::new(Selection::Argmax, None).expect("argmax needs nothing"),
                        &observation,
                        &candidates,
                    )?
                }
                None => dagger
                    .policy
                    .sample(&input, 1, dagger.temperature, &mut rng)?[0],
            };
        } else if noise > 0.0 {
            for d in 0..3 {
                executed.0[d] += noise * unit.sample(&mut rng);
            }
            executed.0[5] += 4.0 * noise * unit.sample(&mut rng);
        }
        episode.step(&executed);
        if first_success.is_none() && episode.success() {
            first_success = Some(t);
        }
        if first_success.is_some_and(|s| t - s == STEPS_AFTER_SUCCESS) {
            return Ok(true);
        }
        t += 1;
    }
    Ok(episode.success())
}

/// One expert demonstration of `task` from `seed`, executed with `noise` or partly by the
/// `dagger` policy (see the module documentation); `None` if an expert-driven episode failed.
pub fn demonstrate(
    task: Task,
    seed: u64,
    noise: f32,
    dagger: Option<&Dagger>,
    env: &EnvConfig,
) -> anyhow::Result<Option<Demo>> {
    let (mut rgb, mut depth, mut actions) = (vec![], vec![], vec![]);
    let (mut ee_pos, mut ee_quat, mut gripper) = (vec![], vec![], vec![]);
    let (mut poses, mut held) = (vec![], vec![]);
    let mut camera = None;
    let mut names = Vec::new();
    let success = run_expert(task, seed, noise, dagger, env, |episode, frame, action| {
        let state = episode.robot_state();
        let privileged = episode.privileged();
        if camera.is_none() {
            camera = Some(episode.camera().clone());
            names = privileged.names.clone();
        }
        rgb.extend_from_slice(&frame.rgb);
        depth.extend_from_slice(&frame.depth);
        actions.push(action.0);
        ee_pos.push(state.ee_position);
        ee_quat.push(state.ee_orientation);
        gripper.push(state.gripper);
        poses.push(privileged.poses);
        held.push(privileged.held);
    })?;
    if !success && dagger.is_none() {
        return Ok(None);
    }
    let camera = camera.expect("an episode has at least one step");
    let k = camera.intrinsics;
    let n = actions.len();
    Ok(Some(Demo {
        instruction: task.instruction().to_string(),
        width: camera.width,
        height: camera.height,
        rgb,
        depth: Some(depth),
        actions,
        ee_pos: Some(ee_pos),
        ee_quat: Some(ee_quat),
        gripper: Some(gripper),
        // The camera does not move during an episode; the layout stores it per step all the same.
        intrinsics: Some(vec![[k.fx, k.fy, k.cx, k.cy]; n]),
        extrinsics: Some(vec![camera.extrinsics(); n]),
        object_names: names,
        object_poses: Some(poses),
        held: Some(held),
        meta: serde_json::json!({
            "task": task.slug(),
            "seed": seed,
            "variant": "nominal",
            "noise": noise,
            "dagger_share": dagger.map(|d| d.share),
            "dagger_temperature": dagger.map(|d| d.temperature),
            "success": success,
        }),
    }))
}
