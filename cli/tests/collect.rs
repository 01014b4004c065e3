//! `verispace collect` writes demonstrations that the dataset reader loads back, step for step
//! what the expert did.

use verispace_cli::collect::{collect, CollectOptions, STEPS_AFTER_SUCCESS};
use verispace_dataset::Reader;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

#[test]
fn collected_demonstrations_replay_the_expert() {
    let dir = std::env::temp_dir().join(format!("verispace-collect-{}", std::process::id()));
    let options = CollectOptions {
        tasks: vec![Task::Stack],
        episodes: 2,
        first_seed: 11,
        out_dir: dir.clone(),
        noise: 0.0,
        env: EnvConfig::default(),
        progress: false,
    };
    let summary = collect(&options).unwrap();
    assert_eq!(summary.demos, 2);
    let reader = Reader::open(&dir.join("stack.hdf5")).unwrap();
    assert_eq!(reader.demo_names(), ["demo_0", "demo_1"]);
    for (i, name) in reader.demo_names().iter().enumerate() {
        let demo = reader.read(name).unwrap();
        assert_eq!(demo.instruction, Task::Stack.instruction());
        assert_eq!(demo.meta["seed"], 11 + i as u64);
        assert_eq!(demo.object_names[..2], ["green block", "yellow block"]);
        // Replaying the recorded actions reproduces the recorded frames and ends in success.
        let mut episode = Episode::new(
            Task::Stack,
            Variant::Nominal,
            11 + i as u64,
            &EnvConfig::default(),
        );
        let mut first_success = None;
        for t in 0..demo.len() {
            assert_eq!(expert::act(episode.world()).0, demo.actions[t], "step {t}");
            assert!(
                episode.render().rgb == demo.frame_rgb(t),
                "frame {t} differs"
            );
            episode.step(&verispace_common::Action(demo.actions[t]));
            if first_success.is_none() && episode.success() {
                first_success = Some(t);
            }
        }
        assert_eq!(
            first_success.map(|t| t + 1 + STEPS_AFTER_SUCCESS),
            Some(demo.len())
        );
        assert_eq!(
            demo.depth.as_ref().unwrap().len(),
            demo.len() * demo.width * demo.height
        );
        assert_eq!(
            demo.object_poses.as_ref().unwrap()[0].len(),
            demo.object_names.len()
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
