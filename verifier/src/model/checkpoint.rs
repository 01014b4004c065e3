//! Checkpoints: a directory with `model.safetensors` (every weight), `tokenizer.json`, and
//! `config.json` holding the [`ModelConfig`] (which includes the ablation switches) and the
//! action statistics. Loading is strict: a missing or mis-shaped tensor is an error that names
//! it.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use verispace_nn::action_tokenizer::ActionStats;

use super::text::TextTokenizer;
use super::verispace::{ModelConfig, VeriSpace};

/// Version of the checkpoint layout.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// `config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    pub format: u32,
    pub model: ModelConfig,
    pub action_stats: ActionStats,
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("checkpoint {path}: config.json: {message}")]
    Config { path: PathBuf, message: String },
    #[error("checkpoint {path}: format {got}, this build reads format {CHECKPOINT_FORMAT}")]
    Format { path: PathBuf, got: u32 },
    #[error("checkpoint {path}: weights: {message}")]
    Weights { path: PathBuf, message: String },
}

/// Fresh weights for `cfg`, drawn from generators seeded by `seed` (so a training run
/// repeats; see `verispace_nn::seeded`), for training or for tests that need a model of the
/// real layout.
pub fn init(
    cfg: ModelConfig,
    text: TextTokenizer,
    stats: ActionStats,
    seed: u64,
    device: &Device,
) -> candle_core::Result<(VeriSpace, VarMap)> {
    let vm = VarMap::new();
    let model = VeriSpace::new(
        cfg,
        text,
        stats,
        verispace_nn::seeded::var_builder(&vm, seed, DType::F32, device),
    )?;
    Ok((model, vm))
}

/// Writes a checkpoint of `model`'s weights (`weights`) to `dir`.
pub fn save(
    dir: &Path,
    model: &VeriSpace,
    stats: &ActionStats,
    text: &TextTokenizer,
    weights: &VarMap,
) -> Result<(), CheckpointError> {
    let io = |message: String| CheckpointError::Io {
        path: dir.to_path_buf(),
        message,
    };
    std::fs::create_dir_all(dir).map_err(|e| io(e.to_string()))?;
    let config = CheckpointConfig {
        format: CHECKPOINT_FORMAT,
        model: model.config().clone(),
        action_stats: stats.clone(),
    };
    let json = serde_json::to_string_pretty(&config).map_err(|e| io(e.to_string()))?;
    std::fs::write(dir.join("config.json"), json + "\n").map_err(|e| io(e.to_string()))?;
    std::fs::write(
        dir.join("tokenizer.json"),
        text.to_json().map_err(|e| io(e.to_string()))? + "\n",
    )
    .map_err(|e| io(e.to_string()))?;
    weights
        .save(dir.join("model.safetensors"))
        .map_err(|e| io(e.to_string()))
}

/// Reads `config.json` of the checkpoint in `dir`.
pub fn read_config(dir: &Path) -> Result<CheckpointConfig, CheckpointError> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| CheckpointError::Io {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let config: CheckpointConfig =
        serde_json::from_str(&text).map_err(|e| CheckpointError::Config {
            path: dir.to_path_buf(),
            message: e.to_string(),
        })?;
    if config.format != CHECKPOINT_FORMAT {
        return Err(CheckpointError::Format {
            path: dir.to_path_buf(),
            got: config.format,
        });
    }
    Ok(config)
}

/// Loads the checkpoint in `dir` onto `device`.
pub fn load(dir: &Path, device: &Device) -> Result<VeriSpace, CheckpointError> {
    let config = read_config(dir)?;
    let text = TextTokenizer::from_file(&dir.join("tokenizer.json"), true).map_err(|e| {
        CheckpointError::Io {
            path: dir.to_path_buf(),
            message: e.to_string(),
        }
    })?;
    let weights = dir.join("model.safetensors");
    if !weights.is_file() {
        return Err(CheckpointError::Io {
            path: weights,
            message: "missing".into(),
        });
    }
    // Safety: the file is memory-mapped read-only; it must not change while the model lives.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, device) }
        .map_err(|e| CheckpointError::Weights {
            path: weights.clone(),
            message: e.to_string(),
        })?;
    VeriSpace::new(config.model, text, config.action_stats, vb).map_err(|e| {
        CheckpointError::Weights {
            path: weights,
            message: e.to_string(),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::prompt::{Layout, Reasoning};
    use crate::model::verispace::tests::stats;
    use candle_core::Tensor;
    use verispace_common::Action;

    fn small() -> (VeriSpace, VarMap, TextTokenizer) {
        let text = crate::model::text::build_tiny_tokenizer(300).unwrap();
        let mut cfg = ModelConfig::tiny(text.vocab_size());
        cfg.vision.image_size = 64;
        cfg.scene.seeds = 8;
        cfg.reasoning = Reasoning::Off;
        cfg.layout = Layout::Paper;
        let (m, vm) = init(cfg, text.clone(), stats(), 0, &Device::Cpu).unwrap();
        (m, vm, text)
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("verispace-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn the_round_trip_is_bit_exact() {
        let (model, vm, text) = small();
        let d = dir("roundtrip");
        save(&d, &model, &stats(), &text, &vm).unwrap();
        let loaded = load(&d, &Device::Cpu).unwrap();
        let saved =
            candle_core::safetensors::load(d.join("model.safetensors"), &Device::Cpu).unwrap();
        let data = vm.data().lock().unwrap();
        assert_eq!(saved.len(), data.len());
        for (name, var) in data.iter() {
            let a: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = saved[name].flatten_all().unwrap().to_vec1().unwrap();
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{name}"
            );
        }
        drop(data);
        let obs = crate::model::verispace::tests::observation(64, 64);
        let c = [
            Action([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            Action([-0.01, 0.01, 0.0, 0.0, 0.0, 0.1, 0.0]),
        ];
        let a = model
            .score(&model.encode_prefix(&obs).unwrap(), &c)
            .unwrap()
            .scores;
        let b = loaded
            .score(&loaded.encode_prefix(&obs).unwrap(), &c)
            .unwrap()
            .scores;
        assert_eq!(a, b);
        assert_eq!(read_config(&d).unwrap().model, *model.config());
    }

    #[test]
    fn missing_or_misshaped_tensors_are_named() {
        let (model, vm, text) = small();
        let d = dir("strict");
        save(&d, &model, &stats(), &text, &vm).unwrap();
        let file = d.join("model.safetensors");
        let mut tensors = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
        let victim = "language_model.model.layers.1.self_attn.q_proj.weight";
        tensors
            .remove(victim)
            .expect("the decoder uses llava-hf names");
        candle_core::safetensors::save(&tensors, &file).unwrap();
        let err = load(&d, &Device::Cpu).err().expect("refused").to_string();
        assert!(err.contains(victim), "{err}");

        tensors.insert(
            victim.to_string(),
            Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&tensors, &file).unwrap();
        let err = load(&d, &Device::Cpu).err().expect("refused").to_string();
        assert!(err.contains(victim) && err.contains("shape"), "{err}");

        std::fs::write(d.join("config.json"), "{\"format\": 7}").unwrap();
        assert!(matches!(
            load(&d, &Device::Cpu),
            Err(CheckpointError::Config { .. } | CheckpointError::Format { .. })
        ));
    }
}
