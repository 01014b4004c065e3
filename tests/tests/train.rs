//! `verispace train` on one short demonstration with a random tiny base policy: preference
//! pairs are built, the verifier starts from the policy's weights, checkpoints load and
//! score, `--resume` continues, the ablation flag changes the trained model, and the replay
//! can be driven by the policy or by a trained verifier choosing among its samples; a second
//! run with the same seed trains the same weights, and `--data-cache` gives later runs the
//! same data.

use candle_core::Device;
use verispace_cli::collect::{demonstrate, Chooser, Dagger};
use verispace_cli::train::{
    build_examples, data_cache, train, CheckpointValidation, Example, Labels, ModelVariant,
    TrainOptions,
};
use verispace_sim::{EnvConfig, Task};
use verispace_tests::fixtures::random_policy_checkpoint;
use verispace_verifier::model::{checkpoint, prompt::Reasoning};

/// The weights of the checkpoint in `dir`, by name.
fn weights_in(dir: &std::path::Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
}

fn state_step(dir: &std::path::Path) -> u64 {
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("train_state.json")).unwrap())
            .unwrap();
    state["step"].as_u64().unwrap()
}

/// Options for a few steps on one short demonstration, with every optional input on.
fn tiny_options(policy: std::path::PathBuf, out: std::path::PathBuf) -> TrainOptions {
    TrainOptions {
        policy,
        out,
        variant: ModelVariant::Verispace,
        tasks: vec![Task::Carrot],
        episodes: 1,
        val_episodes: 1,
        stride: 6,
        candidates: 4,
        temperature: 1.0,
        augment: 0,
        label_dims: verispace_cli::train::DEFAULT_LABEL_DIMS.to_vec(),
        margin: 0.01,
        labels: Labels::Rmse,
        policy_lead: 0,
        noise: 0.005,
        dagger_share: 0.0,
        dagger_temperature: 0.0,
        dagger_verifier: None,
        dagger_k: 8,
        steps: 3,
        batch: 2,
        lr: 1e-3,
        warmup: 1,
        weight_decay: 0.0,
        lambda: 0.1,
        error_aux: 0.5,
        rgb_dropout: 0.5,
        reasoning_candidates: 2,
        checkpoint_every: 3,
        keep_best: false,
        seed: 0,
        plateau_restarts: 0,
        plateau_loss: verispace_cli::train::DEFAULT_PLATEAU_LOSS,
        head_reads_action: true,
        action_point: true,
        sub_points: 2,
        residual_scene: true,
        scene_seeds: Some(6),
        gripper_state: true,
        surface_gap: true,
        keypoint_tokens: true,
        train_vision: false,
        data_cache: None,
        resume: false,
        progress: false,
    }
}

/// Two steps of the cheapest model (no SGAR, no optional inputs) on fewer candidates, for the
/// tests that train several runs.
fn cheap_options(policy: std::path::PathBuf, out: std::path::PathBuf) -> TrainOptions {
    TrainOptions {
        variant: ModelVariant::NoSgar,
        stride: 8,
        candidates: 3,
        steps: 2,
        lambda: 0.0,
        checkpoint_every: 2,
        action_point: false,
        sub_points: 1,
        gripper_state: false,
        surface_gap: false,
        keypoint_tokens: false,
        rgb_dropout: 0.0,
        residual_scene: false,
        scene_seeds: None,
        ..tiny_options(policy, out)
    }
}

/// The examples of the carrot task's first demonstration.
fn first_carrot_examples(
    policy: &verispace_nn::policy::BasePolicy,
    options: &TrainOptions,
) -> Vec<Example> {
    let (examples, _) = build_examples(
        policy,
        None,
        options,
        Task::Carrot,
        0..1,
        &mut <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0),
        &verispace_cli::progress::bar(1, false, "episodes"),
    )
    .unwrap();
    examples
}

#[test]
fn training_builds_pairs_starts_from_the_policy_checkpoints_and_resumes() {
    let root = std::env::temp_dir().join(format!("verispace-train-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    let mut options = tiny_options(policy_dir.clone(), root.join("verispace"));
    let report = train(&options).unwrap();
    assert!(
        report.train_timesteps > 0 && report.val_timesteps > 0,
        "{report:?}"
    );
    // Up to C(4, 2) = 6 pairs per timestep.
    assert!(report.train_pairs > 0 && report.train_pairs <= 6 * report.train_timesteps);
    assert!(report.train_bt_loss.is_finite() && report.train_reasoning_loss > 0.0);
    assert!(report.train_error_aux_loss > 0.0, "{report:?}");
    assert!((0.0..=1.0).contains(&report.val_pair_accuracy));
    // The nearest candidate is never farther than the chosen or an average one.
    assert!(report.val_oracle_error.is_finite() && report.val_oracle_error >= 0.0);
    assert!(report.val_oracle_error <= report.val_chosen_error);
    assert!(report.val_oracle_error <= report.val_random_error);
    assert_eq!(state_step(&options.out), 3);

    // The verifier's frozen vision tower is the policy's.
    let policy_weights = weights_in(&policy_dir);
    let verifier_weights = weights_in(&options.out);
    let difference = |name: &str| weight_difference(&policy_weights, &verifier_weights, name);
    assert_eq!(
        difference("vision_tower.vision_model.embeddings.patch_embedding.weight"),
        0.0
    );
    // So is its keypoint layer, and the 3D keypoint embedding beside it is trained.
    assert_eq!(difference("keypoints.scores.weight"), 0.0);
    assert_eq!(difference("keypoints.mlp_2.weight"), 0.0);
    assert!(verifier_weights.contains_key("keypoints_3d.mlp_1.weight"));
    assert!(verifier_weights.keys().any(|k| k.starts_with("scene.")));
    // The training-only head is saved for `--resume`, so the resume below also checks that
    // it loads.
    assert!(verifier_weights
        .keys()
        .any(|k| k.starts_with(verispace_cli::train::TRAIN_ONLY)));

    let model = checkpoint::load(&options.out, &Device::Cpu).unwrap();
    assert_eq!(model.config().reasoning, Reasoning::Prompted);
    assert!(model.config().reward_reads_action && model.config().action_point);
    assert_eq!(model.config().scene.sub_points, 2);
    assert!(model.config().gripper_state);
    assert!(model.config().surface_gap);
    assert!(model.config().keypoints > 0);
    let before = std::fs::read(options.out.join("model.safetensors")).unwrap();
    options.steps = 5;
    options.checkpoint_every = 5;
    options.resume = true;
    train(&options).unwrap();
    assert_eq!(state_step(&options.out), 5);
    assert_ne!(
        before,
        std::fs::read(options.out.join("model.safetensors")).unwrap()
    );

    // The no-SGAR ablation: no reasoning in the prompt, no reasoning loss.
    options.variant = ModelVariant::NoSgar;
    options.out = root.join("no-sgar");
    options.resume = false;
    options.steps = 2;
    options.checkpoint_every = 2;
    // Also with the paper's reward head and without the action point (the defaults).
    options.head_reads_action = false;
    options.action_point = false;
    options.sub_points = 1;
    options.gripper_state = false;
    options.surface_gap = false;
    options.keypoint_tokens = false;
    options.error_aux = 0.0;
    // And with the vision tower trained.
    options.train_vision = true;
    let report = train(&options).unwrap();
    let trained = weights_in(&options.out);
    let moved = weight_difference(
        &policy_weights,
        &trained,
        "vision_tower.vision_model.embeddings.patch_embedding.weight",
    );
    assert!(moved > 0.0, "--train-vision trains the vision tower");
    options.train_vision = false;
    assert_eq!(report.train_reasoning_loss, 0.0);
    assert_eq!(report.train_error_aux_loss, 0.0);
    let model = checkpoint::load(&options.out, &Device::Cpu).unwrap();
    assert_eq!(model.config().reasoning, Reasoning::Off);
    assert!(!model.config().reward_reads_action && !model.config().action_point);
    assert_eq!(model.config().scene.sub_points, 1);
    assert!(!model.config().gripper_state);
    assert!(!model.config().surface_gap);
    assert_eq!(model.config().keypoints, 0);

    // With the augmentation, each timestep's candidates are the two initial samples and
    // draws from their Gaussian, every draw with the samples' majority gripper (a tie keeps
    // it open); the random policy's own samples would each pick their gripper.
    options.augment = 2;
    let policy = verispace_nn::policy::load_checkpoint(&policy_dir, &Device::Cpu).unwrap();
    let examples = first_carrot_examples(&policy, &options);
    assert!(!examples.is_empty());
    let mut draws = 0;
    for e in &examples {
        assert!(e.candidates.len() <= options.candidates);
        let closed = e.candidates[..2].iter().filter(|a| a.0[6] < 0.5).count();
        let majority = if closed == 2 { 0.0 } else { 1.0 };
        for draw in &e.candidates[2..] {
            assert_eq!(draw.0[6], majority, "{:?}", e.candidates);
            draws += 1;
        }
    }
    assert!(draws > 0, "the augmentation drew candidates");
    let report = train(&options).unwrap();
    assert!(report.train_timesteps > 0, "{report:?}");
    options.augment = options.candidates + 1;
    let refused = train(&options).unwrap_err().to_string();
    assert!(refused.contains("--augment"), "{refused}");
    options.augment = 0;

    // With outcome labels every candidate is costed by the expert's completion after it, and
    // each pair follows the costs, the RMSE deciding only between equal costs.
    options.labels = Labels::Outcome;
    let examples = first_carrot_examples(&policy, &options);
    assert!(!examples.is_empty());
    let cost = |c: Option<usize>| c.unwrap_or(usize::MAX);
    for e in &examples {
        let costs = e
            .costs
            .as_ref()
            .expect("outcome labels cost every candidate");
        assert_eq!(costs.len(), e.candidates.len());
        for &(w, l) in &e.pairs {
            let (w, l) = (w as usize, l as usize);
            assert!(cost(costs[w]) <= cost(costs[l]), "{costs:?} {:?}", e.pairs);
            if costs[w] == costs[l] {
                assert!(e.errors[w] < e.errors[l], "{:?} {:?}", e.errors, e.pairs);
            }
        }
    }
    let report = train(&options).unwrap();
    let cost_pairs = report
        .train_cost_pairs
        .expect("reported with outcome labels");
    assert!(cost_pairs <= report.train_pairs, "{report:?}");
    let chosen = report
        .val_chosen_cheapest
        .expect("reported with outcome labels");
    let random = report
        .val_random_cheapest
        .expect("reported with outcome labels");
    assert!(
        (0.0..=1.0).contains(&chosen) && random > 0.0 && random <= 1.0,
        "{report:?}"
    );

    // With cost labels the same candidates cost the same, and the pairs are the outcome
    // labels' less those between equal costs: a timestep whose candidates all cost the same
    // gives no example.
    options.labels = Labels::Cost;
    let cost_only = first_carrot_examples(&policy, &options);
    assert!(!cost_only.is_empty() && cost_only.len() <= examples.len());
    for e in &cost_only {
        let step = e.observation.step;
        let outcome = examples
            .iter()
            .find(|o| o.observation.step == step)
            .expect("a timestep with cost pairs has outcome pairs");
        assert_eq!(e.costs, outcome.costs, "step {step}");
        let costs = e.costs.as_ref().unwrap();
        let decided_by_cost: Vec<_> = outcome
            .pairs
            .iter()
            .copied()
            .filter(|&(w, l)| costs[w as usize] != costs[l as usize])
            .collect();
        assert_eq!(e.pairs, decided_by_cost, "step {step}");
    }
    for o in &examples {
        let costs = o.costs.as_ref().unwrap();
        let all_equal = costs.iter().all(|c| *c == costs[0]);
        let kept = cost_only
            .iter()
            .any(|e| e.observation.step == o.observation.step);
        assert_eq!(kept, !all_equal, "step {}: {costs:?}", o.observation.step);
    }
    options.labels = Labels::Outcome;

    // With the base policy leading the first steps after each candidate, the same candidates
    // (greedy steps draw nothing from the generator) cost what the policy's steps add, and
    // the pairs still follow the costs.
    options.policy_lead = 3;
    let pool = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
    };
    let led = pool(4).install(|| first_carrot_examples(&policy, &options));
    assert!(!led.is_empty());
    // The candidates of a timestep are costed in parallel; one after another they cost the
    // same, and give the same pairs.
    let serial = pool(1).install(|| first_carrot_examples(&policy, &options));
    assert_eq!(serial.len(), led.len());
    for (s, p) in serial.iter().zip(&led) {
        assert_eq!(
            (&s.costs, &s.pairs),
            (&p.costs, &p.pairs),
            "step {}",
            p.observation.step
        );
    }
    let mut changed = 0;
    for e in &led {
        let step = e.observation.step;
        let Some(plain) = examples.iter().find(|p| p.observation.step == step) else {
            continue;
        };
        assert_eq!(e.candidates, plain.candidates, "step {step}");
        let costs = e
            .costs
            .as_ref()
            .expect("outcome labels cost every candidate");
        for &(w, l) in &e.pairs {
            assert!(cost(costs[w as usize]) <= cost(costs[l as usize]));
        }
        changed += costs
            .iter()
            .zip(plain.costs.as_ref().unwrap())
            .filter(|(a, b)| a != b)
            .count();
    }
    assert!(changed > 0, "the policy's lead changed no candidate's cost");
    options.labels = Labels::Rmse;
    let refused = train(&options).unwrap_err().to_string();
    assert!(refused.contains("--policy-lead"), "{refused}");
    options.policy_lead = 0;

    // With the policy driving every step, the random policy spoils the rollout, yet every
    // step still gives an example labelled by the expert.
    options.variant = ModelVariant::NoSgar;
    options.out = root.join("dagger");
    options.dagger_share = 1.0;
    let report = train(&options).unwrap();
    assert!(report.train_timesteps > 0 && report.val_timesteps > 0);
    // Sampled rather than greedy, the policy's steps still give examples.
    options.dagger_temperature = 1.0;
    let report = train(&options).unwrap();
    assert!(report.train_timesteps > 0);
    // A trained verifier (the first run's) choosing among the policy's samples drives the
    // replay instead.
    options.dagger_verifier = Some(root.join("verispace"));
    options.dagger_k = 3;
    let report = train(&options).unwrap();
    assert!(report.train_timesteps > 0 && report.val_timesteps > 0);
    // Choosing among one sample is executing that sample, so the replay is the sampled one
    // frame for frame; with three, `--dagger-k` is used (more samples are drawn, so the
    // rollout differs whichever the verifier picks).
    let replay = |chooser: Option<Chooser>| {
        let dagger = Dagger {
            policy: verispace_nn::policy::load_checkpoint(&policy_dir, &Device::Cpu).unwrap(),
            share: 1.0,
            temperature: 1.0,
            chooser,
        };
        demonstrate(Task::Carrot, 0, 0.0, Some(&dagger), &EnvConfig::default())
            .unwrap()
            .expect("DAgger episodes are kept")
    };
    let chooser = |k| {
        Some(Chooser {
            verifier: checkpoint::load(&root.join("verispace"), &Device::Cpu).unwrap(),
            k,
        })
    };
    let (sampled, one, three) = (replay(None), replay(chooser(1)), replay(chooser(3)));
    assert!(
        sampled.rgb == one.rgb,
        "one sample: the verifier has no choice"
    );
    assert!(
        sampled.rgb != three.rgb,
        "three samples: --dagger-k is used"
    );
    for (change, flag) in [
        (
            (|o: &mut TrainOptions| o.dagger_k = 0) as fn(&mut TrainOptions),
            "--dagger-k",
        ),
        (|o| o.dagger_temperature = 0.0, "--dagger-temperature"),
        (|o| o.dagger_share = 0.0, "--dagger-share"),
        (
            |o| o.dagger_verifier = Some("no-such-checkpoint".into()),
            "--dagger-verifier",
        ),
    ] {
        let mut bad = options.clone();
        change(&mut bad);
        let refused = format!("{:#}", train(&bad).unwrap_err());
        assert!(refused.contains(flag), "{refused}");
    }
    options.dagger_verifier = None;
    options.dagger_temperature = -1.0;
    let refused = train(&options).unwrap_err().to_string();
    assert!(refused.contains("--dagger-temperature"), "{refused}");
    options.dagger_temperature = 0.0;
    options.dagger_share = 1.5;
    let refused = train(&options).unwrap_err().to_string();
    assert!(refused.contains("--dagger-share"), "{refused}");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_training_run_repeats_with_its_seed() {
    let root = std::env::temp_dir().join(format!("verispace-train-seed-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    // The error head (`--error-aux`, on in `tiny_options`) is drawn fresh too.
    let run = |seed: u64, name: &str| {
        let options = TrainOptions {
            seed,
            ..cheap_options(policy_dir.clone(), root.join(name))
        };
        train(&options).unwrap();
        weights_in(&options.out)
    };
    let (first, again, other) = (run(0, "first"), run(0, "again"), run(1, "other"));
    let names: Vec<&String> = first.keys().collect();
    assert_eq!(names.len(), again.len());
    let total = |b: &std::collections::HashMap<String, candle_core::Tensor>| -> f32 {
        total_weight_difference(&first, b)
    };
    assert_eq!(total(&again), 0.0, "the same seed trains the same weights");
    assert!(total(&other) > 0.0, "another seed trains other weights");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn rgb_dropout_trains_on_greyed_images_and_needs_depth() {
    let root = std::env::temp_dir().join(format!("verispace-train-rgb-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    let run = |rgb_dropout: f64, name: &str| {
        let options = TrainOptions {
            rgb_dropout,
            ..cheap_options(policy_dir.clone(), root.join(name))
        };
        train(&options).unwrap();
        weights_in(&options.out)
    };
    // The same seed and batch order: only the greyed images can make the weights differ.
    let (with, without) = (run(0.9, "with"), run(0.0, "without"));
    assert!(total_weight_difference(&with, &without) > 0.0);

    let refused = |variant: ModelVariant, rgb_dropout: f64| {
        train(&TrainOptions {
            variant,
            rgb_dropout,
            ..cheap_options(policy_dir.clone(), root.join("refused"))
        })
        .unwrap_err()
        .to_string()
    };
    let no_depth = refused(ModelVariant::NoDepth, 0.5);
    assert!(
        no_depth.contains("--rgb-dropout 0.5") && no_depth.contains("depth"),
        "{no_depth}"
    );
    let all = refused(ModelVariant::NoSgar, 1.0);
    assert!(
        all.contains("--rgb-dropout") && all.contains("[0, 1)"),
        "{all}"
    );
    assert!(!root.join("refused").join("model.safetensors").exists());
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_residual_scene_is_served_as_trained_and_needs_the_aggregation() {
    let root = std::env::temp_dir().join(format!("verispace-train-res-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    let options = TrainOptions {
        residual_scene: true,
        scene_seeds: Some(5),
        ..cheap_options(policy_dir.clone(), root.join("residual"))
    };
    train(&options).unwrap();
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(options.out.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["model"]["scene"]["residual"], true, "{config}");
    assert_eq!(config["model"]["scene"]["seeds"], 5, "{config}");
    // The checkpoint loads with the residual encoding it was trained with.
    let model = checkpoint::load(&options.out, &Device::Cpu).expect("the trained checkpoint loads");
    assert!(model.config().scene.residual);

    let refused = train(&TrainOptions {
        variant: ModelVariant::Voxel,
        ..options.clone()
    })
    .unwrap_err()
    .to_string();
    assert!(
        refused.contains("--residual-scene") && refused.contains("voxel"),
        "{refused}"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn the_data_cache_gives_later_runs_the_same_data_and_refuses_other_data_options() {
    let root = std::env::temp_dir().join(format!("verispace-train-cache-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    let cache = root.join("cache");
    let cached = |name: &str| TrainOptions {
        data_cache: Some(cache.clone()),
        ..cheap_options(policy_dir.clone(), root.join(name))
    };
    let weights = |o: &TrainOptions| weights_in(&o.out);

    let plain = cheap_options(policy_dir.clone(), root.join("plain"));
    let plain_report = train(&plain).unwrap();
    assert!(!plain_report.data_from_cache);

    // The first run builds and stores the data, and trains what it would have without it.
    let first = cached("first");
    let report = train(&first).unwrap();
    assert!(!report.data_from_cache, "nothing stored yet");
    assert!(cache.join(data_cache::KEY_FILE).exists());
    assert!(cache.join(data_cache::EXAMPLES_FILE).exists());
    assert_eq!(
        total_weight_difference(&weights(&plain), &weights(&first)),
        0.0
    );

    // A later run reads it back and trains the same weights from it.
    let again = cached("again");
    let report = train(&again).unwrap();
    assert!(report.data_from_cache);
    assert_eq!(report.train_pairs, plain_report.train_pairs);
    assert_eq!(report.val_pairs, plain_report.val_pairs);
    assert_eq!(
        total_weight_difference(&weights(&plain), &weights(&again)),
        0.0
    );

    // Another variant, and other optimiser options, train on the same data.
    let rgb = TrainOptions {
        variant: ModelVariant::NoDepth,
        lr: 5e-4,
        ..cached("rgb")
    };
    let report = train(&rgb).unwrap();
    assert!(report.data_from_cache);
    assert_eq!(report.train_pairs, plain_report.train_pairs);

    // Other data options are refused, with the fields that differ.
    let error = train(&TrainOptions {
        seed: 1,
        candidates: 4,
        ..cached("other")
    })
    .unwrap_err()
    .to_string();
    assert!(error.contains("candidates: 3 there, 4 here"), "{error}");
    assert!(error.contains("seed: 0 there, 1 here"), "{error}");
    assert!(!root.join("other").join("model.safetensors").exists());
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_run_that_never_leaves_the_plateau_starts_again_from_fresh_weights() {
    let root = std::env::temp_dir().join(format!("verispace-train-plateau-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    let options = |name: &str, plateau_restarts: usize, plateau_loss: f32| TrainOptions {
        plateau_restarts,
        plateau_loss,
        ..cheap_options(policy_dir.clone(), root.join(name))
    };
    let weights = |o: &TrainOptions| weights_in(&o.out);

    let plain = options("plain", 0, 1e-6);
    let plain_report = train(&plain).unwrap();
    assert_eq!(plain_report.attempt, 0, "no restarts allowed");
    assert!(plain_report.plateaued_bt_losses.is_empty());

    // A threshold that no loss reaches leaves the run exactly as it was.
    let unmoved = options("unmoved", 2, 100.0);
    let report = train(&unmoved).unwrap();
    assert_eq!(report.attempt, 0);
    assert_eq!(
        total_weight_difference(&weights(&plain), &weights(&unmoved)),
        0.0
    );

    // A threshold that every loss reaches restarts it, once.
    let mut restarted = options("restarted", 1, 1e-6);
    let report = train(&restarted).unwrap();
    assert_eq!(report.attempt, 1, "{report:?}");
    assert_eq!(
        report.plateaued_bt_losses,
        [plain_report.train_bt_loss],
        "the first attempt is the plain run"
    );
    assert_eq!(
        report.checkpoints.len(),
        1,
        "the served attempt's checkpoints"
    );
    assert_eq!(
        report.checkpoints[0].train_bt_loss,
        Some(report.train_bt_loss),
        "the guard reads each checkpoint's loss window, the last one's is the run's"
    );
    assert!(
        total_weight_difference(&weights(&plain), &weights(&restarted)) > 0.0,
        "fresh weights"
    );
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(restarted.out.join("train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["attempt"], 1);
    assert_eq!(state["step"], 2);

    // A resume continues the served attempt, and with no restart left serves it.
    restarted.steps = 3;
    restarted.resume = true;
    let resumed = train(&restarted).unwrap();
    assert_eq!(resumed.attempt, 1);
    assert_eq!(resumed.plateaued_bt_losses.len(), 1);
    assert_eq!(state_step(&restarted.out), 3);

    let error = train(&options("nan", 1, f32::NAN)).unwrap_err().to_string();
    assert!(error.contains("--plateau-loss"), "{error}");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn keep_best_serves_the_best_held_out_checkpoint_and_resumes_from_the_last() {
    let root = std::env::temp_dir().join(format!("verispace-train-best-{}", std::process::id()));
    let policy_dir = root.join("policy");
    random_policy_checkpoint(&policy_dir);
    let mut options = TrainOptions {
        steps: 4,
        lr: 1e-2,
        checkpoint_every: 1,
        keep_best: true,
        ..cheap_options(policy_dir.clone(), root.join("best"))
    };
    let last = options.out.join(verispace_cli::train::LAST_CHECKPOINT);
    let load =
        |dir: &std::path::Path| std::fs::read(dir.join("model.safetensors")).expect("a checkpoint");
    // The first of the best: a tie goes to the earlier checkpoint.
    let best = |c: &[CheckpointValidation]| {
        c.iter().fold(c[0], |b, x| {
            if x.val_pair_accuracy > b.val_pair_accuracy {
                *x
            } else {
                b
            }
        })
    };

    let report = train(&options).unwrap();
    let steps: Vec<usize> = report.checkpoints.iter().map(|c| c.step).collect();
    assert_eq!(steps, [1, 2, 3, 4]);
    let chosen = best(&report.checkpoints);
    assert_eq!(report.served_step, chosen.step, "{report:?}");
    assert_eq!(report.val_pair_accuracy, chosen.val_pair_accuracy);
    assert_eq!(state_step(&options.out), 4);
    assert_eq!(
        load(&options.out) == load(&last),
        chosen.step == 4,
        "--out holds the best checkpoint, {} the last",
        last.display()
    );

    // The last checkpoint, as a plain run would have left it, resumed without --keep-best
    // for reference.
    let reference = root.join("reference");
    std::fs::create_dir_all(&reference).unwrap();
    for file in ["model.safetensors", "config.json", "tokenizer.json"] {
        std::fs::copy(last.join(file), reference.join(file)).unwrap();
    }
    std::fs::copy(
        options.out.join("train_state.json"),
        reference.join("train_state.json"),
    )
    .unwrap();
    train(&TrainOptions {
        steps: 5,
        resume: true,
        keep_best: false,
        out: reference.clone(),
        ..options.clone()
    })
    .unwrap();

    options.steps = 5;
    options.resume = true;
    let resumed = train(&options).unwrap();
    assert_eq!(resumed.checkpoints.len(), 5);
    assert_eq!(
        resumed.checkpoints[..4]
            .iter()
            .map(|c| c.val_pair_accuracy)
            .collect::<Vec<_>>(),
        report
            .checkpoints
            .iter()
            .map(|c| c.val_pair_accuracy)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        load(&last),
        load(&reference),
        "resumed from the last checkpoint"
    );
    let chosen = best(&resumed.checkpoints);
    assert_eq!(resumed.served_step, chosen.step);
    // Validated again from `--out` when the best is the first run's.
    assert!(
        (resumed.val_pair_accuracy - chosen.val_pair_accuracy).abs() < 1e-6,
        "{resumed:?}"
    );
    std::fs::remove_dir_all(&root).ok();
}

/// The summed absolute difference of every weight of `a` from the same weight in `b`.
fn total_weight_difference(
    a: &std::collections::HashMap<String, candle_core::Tensor>,
    b: &std::collections::HashMap<String, candle_core::Tensor>,
) -> f32 {
    a.keys().map(|n| weight_difference(a, b, n)).sum()
}

/// The summed absolute difference of the weight `name` in two checkpoints.
fn weight_difference(
    a: &std::collections::HashMap<String, candle_core::Tensor>,
    b: &std::collections::HashMap<String, candle_core::Tensor>,
    name: &str,
) -> f32 {
    (&a[name] - &b[name])
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}
