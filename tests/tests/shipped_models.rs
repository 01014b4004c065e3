//! The checkpoints the repository ships: the base policy and every VeriSpace checkpoint load
//! with the current code, each verifier holds its variant's switches and was trained from its
//! policy (its frozen vision tower is that policy's), and on a simulator frame the verifiers
//! score the policy's own candidates with finite scores that tell them apart. Both policies
//! (the first one, `models/policy`, and the served one that `deploy/reproduce-policy.sh`
//! trained from nothing) decode their action tokens in parallel and sample distinct, finite
//! candidates; the verifiers in `models/verifiers-from-scratch`, `models/verifiers-outcome` and
//! `models/verifiers-policy-lead` were trained on the second one's candidates, the latter two
//! with outcome labels (the last, the served set, with the policy's own continuation in them).
//! Every entry point defaults to that stack.

use std::path::{Path, PathBuf};

use candle_core::Device;
use clap::Parser;
use rand::SeedableRng;
use verispace_cli::demo::DemoOptions;
use verispace_cli::eval::EvalOptions;
use verispace_common::config::{self, ConfigArgs};
use verispace_common::Action;
use verispace_nn::policy;
use verispace_sampler::native::NativeConfig;
use verispace_sim::render::Frame;
use verispace_sim::{EnvConfig, Episode, Task, Variant};
use verispace_verifier::model::checkpoint;
use verispace_verifier::model::prompt::Reasoning;
use verispace_verifier::model::scene::Aggregation;
use verispace_verifier::model::verispace::ModelConfig;

fn models() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models")
}

/// Each verifier directory of a shipped set (`models/` and `models/verifiers-from-scratch/`) and
/// what its configuration must say.
fn shipped_verifiers() -> Vec<(&'static str, fn(&ModelConfig) -> bool)> {
    vec![
        ("verispace", |c| {
            c.use_depth
                && c.scene.d3se
                && c.scene.aggregation == Aggregation::Gla
                && c.reasoning != Reasoning::Off
        }),
        ("verispace-no-depth", |c| !c.use_depth),
        ("verispace-no-d3se", |c| c.use_depth && !c.scene.d3se),
        ("verispace-fps", |c| c.scene.aggregation == Aggregation::Fps),
        ("verispace-voxel", |c| {
            c.scene.aggregation == Aggregation::Voxel
        }),
        ("verispace-no-sgar", |c| {
            c.use_depth && c.reasoning == Reasoning::Off
        }),
    ]
}

/// The frozen vision tower's first weight, which a verifier shares with the policy it was
/// trained from.
const PATCH_EMBEDDING: &str = "vision_tower.vision_model.embeddings.patch_embedding.weight";

fn tensor(dir: &Path, name: &str) -> Vec<f32> {
    let weights = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    weights[name].flatten_all().unwrap().to_vec1().unwrap()
}

/// Loads the policy checkpoint in `dir` and samples eight candidates at temperature 1 on the
/// episode's first frame, checking that they are finite and not all alike.
fn sample_candidates(dir: &Path, episode: &Episode, frame: &Frame) -> Vec<Action> {
    let base = policy::load_checkpoint(dir, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let input = base
        .input(
            &frame.rgb,
            frame.width,
            frame.height,
            episode.task.instruction(),
        )
        .unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    assert!(base.config().parallel_decoding, "{}", dir.display());
    let candidates = base.sample(&input, 8, 1.0, &mut rng).unwrap();
    assert_eq!(candidates.len(), 8);
    assert!(candidates.iter().all(|a| a.0.iter().all(|v| v.is_finite())));
    assert!(
        candidates.windows(2).any(|w| w[0].0 != w[1].0),
        "{}: eight samples at temperature 1 are all alike: {candidates:?}",
        dir.display()
    );
    candidates
}

fn carrot_episode() -> (Episode, Frame) {
    let episode = Episode::new(Task::Carrot, Variant::Nominal, 7, &EnvConfig::default());
    let frame = episode.render();
    (episode, frame)
}

/// Samples the candidates of the policy in `policy_dir` (see [`sample_candidates`]), then loads
/// each verifier `(name, holds)` from `verifiers/name`, checks its configuration with `holds`,
/// checks that it was trained from that policy (its frozen vision tower is the policy's) and
/// that it scores the candidates with finite scores that tell them apart.
fn check_verifiers(
    policy_dir: &Path,
    verifiers: &Path,
    expected: &[(&str, fn(&ModelConfig) -> bool)],
) {
    let dev = Device::Cpu;
    let (episode, frame) = carrot_episode();
    let candidates = sample_candidates(policy_dir, &episode, &frame);
    let obs = episode.observation("arm", &frame, 0);
    let policy_patches = tensor(policy_dir, PATCH_EMBEDDING);
    for (name, holds) in expected {
        let dir = verifiers.join(name);
        let config = checkpoint::read_config(&dir).unwrap();
        assert!(holds(&config.model), "{name}: {:?}", config.model);
        assert_eq!(
            tensor(&dir, PATCH_EMBEDDING),
            policy_patches,
            "{} was not trained from {}",
            dir.display(),
            policy_dir.display()
        );
        let model = checkpoint::load(&dir, &dev).unwrap();
        let scores = model
            .score(&model.encode_prefix(&obs).unwrap(), &candidates)
            .unwrap()
            .scores;
        assert_eq!(scores.len(), candidates.len());
        assert!(scores.iter().all(|s| s.is_finite()), "{name}: {scores:?}");
        let spread = scores.iter().cloned().fold(f32::MIN, f32::max)
            - scores.iter().cloned().fold(f32::MAX, f32::min);
        assert!(
            spread > 0.0,
            "{name} scores every candidate alike: {scores:?}"
        );
    }
}

/// The `verispace train` options a checkpoint's training record holds.
fn training_options(dir: &Path) -> serde_json::Value {
    let path = dir.join("train_state.json");
    let state =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut state: serde_json::Value = serde_json::from_str(&state).unwrap();
    state["options"].take()
}

#[test]
fn the_shipped_policy_and_verifiers_load_and_score_the_policys_candidates() {
    check_verifiers(&models().join("policy"), &models(), &shipped_verifiers());
}

#[test]
fn the_verifiers_trained_on_the_policy_from_scratch_score_its_candidates() {
    let policy = models().join("policy-from-scratch");
    check_verifiers(
        &policy,
        &models().join("verifiers-from-scratch"),
        &shipped_verifiers(),
    );
    // The verifiers trained on outcome labels, which their training record names.
    let outcome = models().join("verifiers-outcome");
    let verifiers = shipped_verifiers();
    check_verifiers(&policy, &outcome, &verifiers);
    for (name, _) in &verifiers {
        let options = training_options(&outcome.join(name));
        assert_eq!(options["labels"], "outcome", "{name}: {options}");
    }
    // The verifiers trained on outcome labels with four steps of the policy's own
    // continuation (`--policy-lead 4`).
    let lead = models().join("verifiers-policy-lead");
    check_verifiers(&policy, &lead, &verifiers);
    for (name, _) in &verifiers {
        let options = training_options(&lead.join(name));
        assert_eq!(options["labels"], "outcome", "{name}: {options}");
        assert_eq!(options["policy_lead"], 4, "{name}: {options}");
    }
}

/// `verispace eval`, `verispace demo`, the sampler's native backend and the `deploy/` configs
/// default to one base policy and one verifier set, the verifier trained from that policy, so
/// that the demo, the evaluation and a deployment from the configs run the same models. The
/// served verifier is the one the README's evaluation measured best, trained with the
/// policy's own continuation in its labels.
#[test]
fn every_entry_point_defaults_to_the_same_shipped_stack() {
    #[derive(clap::Parser)]
    struct Eval {
        #[command(flatten)]
        options: EvalOptions,
    }
    #[derive(clap::Parser)]
    struct Demo {
        #[command(flatten)]
        options: DemoOptions,
    }
    let eval = Eval::parse_from(["eval"]).options;
    let demo = Demo::parse_from(["demo"]).options;
    let root = models().join("..");
    let deploy = |file: &str| ConfigArgs {
        config: Some(root.join("deploy").join(file)),
        ..ConfigArgs::default()
    };
    // A prefix no variable has, so that the environment cannot change what is checked.
    let unset = "VERISPACE_SHIPPED_STACK_TEST_";
    let sampler: verispace_sampler::Config = config::load(&deploy("sampler.toml"), unset).unwrap();
    let verifier: verispace_verifier::Config =
        config::load(&deploy("verifier.toml"), unset).unwrap();
    let coordinator: verispace_coordinator::Config =
        config::load(&deploy("coordinator.toml"), unset).unwrap();

    assert_eq!(demo.policy, eval.policy);
    assert_eq!(sampler.policy.native.checkpoint, eval.policy);
    assert_eq!(NativeConfig::default().checkpoint, eval.policy);
    let served_policy = policy::load_checkpoint(&root.join(&eval.policy), &Device::Cpu).unwrap();
    assert_eq!(
        coordinator.action_ranges,
        Some(served_policy.action_tokenizer().stats().ranges()),
        "deploy/coordinator.toml's action_ranges are not the served policy's"
    );
    assert_eq!(
        coordinator.selection, demo.selection,
        "the demo and deploy/coordinator.toml choose by different rules"
    );
    assert_eq!(demo.verifier, eval.models.join("verispace"));
    assert_eq!(verifier.checkpoint.as_ref(), Some(&demo.verifier));
    let served = training_options(&root.join(&demo.verifier));
    assert_eq!(served["labels"], "outcome", "{served}");
    assert_eq!(served["policy_lead"], 4, "{served}");
    assert_eq!(
        tensor(&root.join(&demo.verifier), PATCH_EMBEDDING),
        tensor(&root.join(&eval.policy), PATCH_EMBEDDING),
        "the served verifier {} was not trained from the served policy {}",
        demo.verifier.display(),
        eval.policy.display()
    );
}
