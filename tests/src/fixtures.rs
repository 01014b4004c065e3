//! Untrained checkpoints with the real layout: what the multi-process tests serve when they
//! need the real sampler and replica code but not trained weights.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use verispace_nn::action_tokenizer::ActionStats;
use verispace_nn::policy::{self, BasePolicy, PolicyConfig};
use verispace_nn::text::TextTokenizer;
use verispace_verifier::model::checkpoint;
use verispace_verifier::model::verispace::ModelConfig;

/// The repository's tiny tokenizer.
pub fn tiny_tokenizer() -> TextTokenizer {
    let path: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny/tokenizer.json");
    TextTokenizer::from_file(&path, true).expect("models/tiny/tokenizer.json")
}

/// Action statistics in the range the simulator's expert uses.
pub fn sim_action_stats() -> ActionStats {
    ActionStats {
        q01: [-0.03, -0.03, -0.03, -0.01, -0.01, -0.25, 0.0],
        q99: [0.03, 0.03, 0.03, 0.01, 0.01, 0.25, 1.0],
        mask: [true, true, true, true, true, true, false],
    }
}

/// A freshly initialised tiny base policy saved to `dir`.
pub fn random_policy_checkpoint(dir: &Path) {
    let text = tiny_tokenizer();
    let cfg = PolicyConfig::tiny(text.vocab_size(), sim_action_stats());
    let vm = VarMap::new();
    BasePolicy::new(
        cfg.clone(),
        text.clone(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .expect("tiny policy");
    policy::save_checkpoint(dir, &cfg, &text, &vm).expect("save the policy");
}

/// A freshly initialised tiny VeriSpace model saved to `dir`, its weights drawn from `seed`
/// (two seeds, two different models).
pub fn random_verifier_checkpoint(dir: &Path, seed: u64) {
    let text = tiny_tokenizer();
    let cfg = ModelConfig::tiny(text.vocab_size());
    let (model, vm) = checkpoint::init(cfg, text.clone(), sim_action_stats(), seed, &Device::Cpu)
        .expect("tiny verifier");
    checkpoint::save(dir, &model, &sim_action_stats(), &text, &vm).expect("save the verifier");
}
