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

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use verispace_dataset::{Demo, Writer};
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

/// Steps kept after the first success.
pub const STEPS_AFTER_SUCCESS: usize = 3;

/// What to collect.
#[derive(Clone, Debug)]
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
    /// Show a progress bar on stderr.
    pub progress: bool,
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
    let bar = if options.progress {
        ProgressBar::new((options.tasks.len() * options.episodes) as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} demos  {msg}  [{elapsed} < {eta}]")
            .expect("literal template"),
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
        });
        let mut writer = Writer::create(&path, &env_args)?;
        let mut seed = options.first_seed;
        let mut written = 0;
        while written < options.episodes {
            bar.set_message(format!("{task} seed {seed}"));
            match demonstrate(*task, seed, options.noise, &options.env) {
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

/// One expert demonstration of `task` from `seed`, executed with `noise` (see the module
/// documentation), or `None` if the expert failed.
pub fn demonstrate(task: Task, seed: u64, noise: f32, env: &EnvConfig) -> Option<Demo> {
    let mut episode = Episode::new(task, Variant::Nominal, seed, env);
    let mut rng = StdRng::seed_from_u64(seed ^ 0xDA27);
    let unit = Normal::new(0.0f32, 1.0).expect("unit normal");
    let camera = episode.camera().clone();
    let names = episode.privileged().names;
    let mut demo = Demo {
        instruction: task.instruction().to_string(),
        width: camera.width,
        height: camera.height,
        rgb: vec![],
        depth: Some(vec![]),
        actions: vec![],
        ee_pos: Some(vec![]),
        ee_quat: Some(vec![]),
        gripper: Some(vec![]),
        intrinsics: Some(vec![]),
        extrinsics: Some(vec![]),
        object_names: names,
        object_poses: Some(vec![]),
        held: Some(vec![]),
        meta: serde_json::json!({
            "task": task.slug(),
            "seed": seed,
            "variant": "nominal",
            "noise": noise,
            "success": true,
        }),
    };
    let mut after_success = None;
    while !episode.done() {
        let frame = episode.render();
        let state = episode.robot_state();
        let privileged = episode.privileged();
        let action = expert::act(episode.world());
        let k = camera.intrinsics;
        demo.rgb.extend_from_slice(&frame.rgb);
        push(&mut demo.depth, &frame.depth);
        demo.actions.push(action.0);
        push_one(&mut demo.ee_pos, state.ee_position);
        push_one(&mut demo.ee_quat, state.ee_orientation);
        push_one(&mut demo.gripper, state.gripper);
        push_one(&mut demo.intrinsics, [k.fx, k.fy, k.cx, k.cy]);
        push_one(&mut demo.extrinsics, camera.extrinsics());
        push_one(&mut demo.object_poses, privileged.poses);
        push_one(&mut demo.held, privileged.held);
        let mut executed = action;
        if noise > 0.0 {
            for d in 0..3 {
                executed.0[d] += noise * unit.sample(&mut rng);
            }
            executed.0[5] += 4.0 * noise * unit.sample(&mut rng);
        }
        episode.step(&executed);
        if after_success.is_none() && episode.success() {
            after_success = Some(0);
        }
        if let Some(n) = after_success.as_mut() {
            *n += 1;
            if *n > STEPS_AFTER_SUCCESS {
                return Some(demo);
            }
        }
    }
    episode.success().then_some(demo)
}

fn push<T: Clone>(field: &mut Option<Vec<T>>, values: &[T]) {
    field
        .as_mut()
        .expect("collected field")
        .extend_from_slice(values);
}

fn push_one<T>(field: &mut Option<Vec<T>>, value: T) {
    field.as_mut().expect("collected field").push(value);
}
