//! `verispace train-policy` on a handful of demonstrations: it writes a checkpoint that loads,
//! and `--resume` continues from the step it stopped at, and from the training-only heads,
//! switching to parallel decoding when asked; a second run of the same options trains the same
//! weights.

use verispace_cli::collect::{collect, CollectOptions};
use verispace_cli::train_policy::{train_policy, TrainPolicyOptions};
use verispace_sim::{EnvConfig, Task};

/// The training-only heads `train-policy` keeps beside the checkpoint in `dir`.
fn training_heads(dir: &std::path::Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(
        dir.join("train_heads.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap()
}

/// The weights of the checkpoint in `dir`.
fn checkpoint_weights(
    dir: &std::path::Path,
) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(dir.join("model.safetensors"), &candle_core::Device::Cpu)
        .unwrap()
}

/// The largest element-wise difference between two sets of the same named tensors.
fn largest_difference(
    a: &std::collections::HashMap<String, candle_core::Tensor>,
    b: &std::collections::HashMap<String, candle_core::Tensor>,
) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .map(|(name, t)| {
            (t - &b[name])
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .fold(0.0, f32::max)
}

#[test]
fn training_writes_checkpoints_and_resumes() {
    let root = std::env::temp_dir().join(format!("verispace-train-policy-{}", std::process::id()));
    let data = root.join("data");
    collect(&CollectOptions {
        tasks: vec![Task::Carrot, Task::Stack],
        episodes: 3,
        first_seed: 0,
        out_dir: data.clone(),
        noise: 0.0,
        env: EnvConfig::default(),
        dagger: None,
        progress: false,
    })
    .unwrap();
    let mut options = TrainPolicyOptions {
        data,
        out: root.join("policy"),
        tokenizer: std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models/tiny/tokenizer.json"),
        steps: 4,
        batch: 2,
        lr: 1e-3,
        warmup: 2,
        decay_steps: 2,
        weight_decay: 0.0,
        checkpoint_every: 2,
        val_demos: 1,
        label_sigma: 4.0,
        pointing_weight: 1.0,
        state_weight: 1.0,
        seed: 0,
        resume: false,
        parallel_decoding: false,
        progress: false,
    };
    let report = train_policy(&options).unwrap();
    assert_eq!(report.steps, 4);
    assert!(report.val_samples > 0 && report.train_samples > report.val_samples);
    assert!(report.val_loss.is_finite() && report.train_loss.is_finite());
    assert!((0.0..=1.0).contains(&report.train_pointing_accuracy));
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(options.out.join("train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["step"], 4);
    let before = std::fs::read(options.out.join("model.safetensors")).unwrap();
    // The training-only heads are kept beside the checkpoint for a resumed run.
    let heads_before = training_heads(&options.out);
    assert!(
        heads_before.contains_key("state.weight"),
        "{:?}",
        heads_before.keys()
    );
    assert!(
        heads_before.contains_key("position.weight"),
        "{:?}",
        heads_before.keys()
    );

    let policy =
        verispace_nn::policy::load_checkpoint(&options.out, &candle_core::Device::Cpu).unwrap();
    assert!(!policy.config().parallel_decoding);

    // The same command again trains the same weights and heads; another seed, others.
    let rerun = |seed: u64, name: &str| {
        let out = root.join(name);
        train_policy(&TrainPolicyOptions {
            out: out.clone(),
            seed,
            ..options.clone()
        })
        .unwrap();
        (checkpoint_weights(&out), training_heads(&out))
    };
    let first = (checkpoint_weights(&options.out), heads_before.clone());
    let (again, other) = (rerun(0, "again"), rerun(1, "other"));
    assert_eq!(largest_difference(&first.0, &again.0), 0.0);
    assert_eq!(largest_difference(&first.1, &again.1), 0.0);
    assert!(largest_difference(&first.0, &other.0) > 0.0);

    // Resume to step 6 in parallel decoding: the weights change, the step count goes on
    // from 4.
    options.steps = 6;
    options.resume = true;
    options.parallel_decoding = true;
    train_policy(&options).unwrap();
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(options.out.join("train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["step"], 6);
    assert_ne!(
        before,
        std::fs::read(options.out.join("model.safetensors")).unwrap()
    );
    // The resumed run went on from the saved heads: a fresh initialisation would sit far from
    // them, two small steps do not.
    let heads_after = training_heads(&options.out);
    let moved: f32 = (&heads_after["state.weight"] - &heads_before["state.weight"])
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(
        moved > 0.0 && moved < 0.01,
        "the state head moved by {moved}"
    );

    let policy =
        verispace_nn::policy::load_checkpoint(&options.out, &candle_core::Device::Cpu).unwrap();
    assert!(policy.config().parallel_decoding);
    let stats = &policy.config().action_stats;
    assert!(stats.q01[0] < 0.0 && stats.q99[0] > 0.0, "{stats:?}");
    assert!(!stats.mask[6], "the gripper is not normalised");
    std::fs::remove_dir_all(&root).ok();
}
