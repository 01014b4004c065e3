//! `verispace collect` writes demonstrations that the dataset reader loads back, step for step
//! what the expert did.

use verispace_cli::collect::{collect, demonstrate, CollectOptions, Dagger, STEPS_AFTER_SUCCESS};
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
        dagger: None,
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

#[test]
fn a_dagger_episode_records_the_expert_on_the_states_the_policy_drives_into() {
    let text = verispace_nn::text::TextTokenizer::from_file(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny/tokenizer.json"),
        true,
    )
    .unwrap();
    let expert_only = demonstrate(Task::Carrot, 3, 0.0, None, &EnvConfig::default())
        .unwrap()
        .expect("the expert succeeds");
    let stats = verispace_cli::train_policy::action_stats(expert_only.actions.iter());
    let cfg = verispace_nn::policy::PolicyConfig::tiny(text.vocab_size(), stats);
    let (policy, _weights) =
        verispace_nn::policy::init(cfg, text, 0, &candle_core::Device::Cpu).unwrap();
    // An untrained policy drives every step, so the episode fails, and is kept all the same.
    let dagger = Dagger {
        policy,
        share: 1.0,
        temperature: 0.0,
        chooser: None,
    };
    let demo = demonstrate(Task::Carrot, 3, 0.0, Some(&dagger), &EnvConfig::default())
        .unwrap()
        .expect("DAgger episodes are kept");
    assert_eq!(demo.meta["success"], false);
    assert_eq!(demo.meta["dagger_share"], 1.0);
    assert_eq!(demo.len(), 60, "a failed episode runs to the limit");
    // The first state is the layout's, so its label is the expert's first action; later
    // states are the policy's, and the labels are what the expert would do there.
    assert_eq!(demo.actions[0], expert_only.actions[0]);
    assert!(
        demo.frame_rgb(5) != expert_only.frame_rgb(5),
        "the policy drove"
    );
    // Sampled rather than greedy, the policy drives elsewhere, and the file says how.
    let sampling = Dagger {
        temperature: 1.0,
        ..dagger
    };
    let sampled = demonstrate(Task::Carrot, 3, 0.0, Some(&sampling), &EnvConfig::default())
        .unwrap()
        .expect("DAgger episodes are kept");
    assert_eq!(sampled.meta["dagger_temperature"], 1.0);
    assert_eq!(sampled.actions[0], expert_only.actions[0]);
    assert!(
        sampled.frame_rgb(5) != demo.frame_rgb(5),
        "the sampled actions differ from the greedy ones"
    );
    assert!(verispace_cli::collect::check_dagger_temperature(-0.5)
        .unwrap_err()
        .to_string()
        .contains("--dagger-temperature"));
}
