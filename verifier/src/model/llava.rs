//! LLaVA-1.5-7B (CLIP ViT-L/14-336 and Vicuna-7B) as the VeriSpace backbone, read from a
//! llava-hf checkpoint: sharded safetensors listed in `model.safetensors.index.json`, with
//! the names `vision_tower.vision_model.*`, `multi_modal_projector.linear_{1,2}.*` and
//! `language_model.{model.*, lm_head.*}`. VeriSpace's own weights (`scene.*`,
//! `reward_head.*`, `action_values.*` and the LoRA adapters `adapters.*`) come from a separate
//! safetensors file, as a fine-tune ships them. Weights are read as f32.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use verispace_nn::action_tokenizer::ActionStats;

use super::checkpoint::CheckpointError;
use super::text::TextTokenizer;
use super::verispace::{ModelConfig, VeriSpace};

/// The name of the shard index in a sharded Hugging Face checkpoint.
pub const INDEX: &str = "model.safetensors.index.json";

/// The safetensors files of the checkpoint in `dir`: the shards its index names (each once,
/// in order), or its single `model.safetensors`.
pub fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let index = dir.join(INDEX);
    if !index.is_file() {
        let single = dir.join("model.safetensors");
        return if single.is_file() {
            Ok(vec![single])
        } else {
            Err(CheckpointError::Io {
                path: dir.to_path_buf(),
                message: format!("neither {INDEX} nor model.safetensors"),
            })
        };
    }
    let text = std::fs::read_to_string(&index).map_err(|e| CheckpointError::Io {
        path: index.clone(),
        message: e.to_string(),
    })?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| CheckpointError::Config {
            path: index.clone(),
            message: e.to_string(),
        })?;
    let map = json["weight_map"]
        .as_object()
        .ok_or_else(|| CheckpointError::Config {
            path: index.clone(),
            message: "no `weight_map` object".into(),
        })?;
    let files: BTreeSet<&str> = map.values().filter_map(|v| v.as_str()).collect();
    let files: Vec<PathBuf> = files.into_iter().map(|f| dir.join(f)).collect();
    if let Some(missing) = files.iter().find(|f| !f.is_file()) {
        return Err(CheckpointError::Io {
            path: missing.clone(),
            message: "shard listed in the index is missing".into(),
        });
    }
    Ok(files)
}

/// Loads VeriSpace on a llava-hf backbone in `base` and VeriSpace's own weights in
/// `verispace_weights`. Strict: a tensor missing from both, or of the wrong shape, is named.
pub fn load(
    base: &Path,
    verispace_weights: &Path,
    cfg: ModelConfig,
    text: TextTokenizer,
    stats: ActionStats,
    device: &Device,
) -> Result<VeriSpace, CheckpointError> {
    let mut files = shard_files(base)?;
    if !verispace_weights.is_file() {
        return Err(CheckpointError::Io {
            path: verispace_weights.to_path_buf(),
            message: "missing".into(),
        });
    }
    files.push(verispace_weights.to_path_buf());
    // Safety: the files are memory-mapped read-only and must not change while the model lives.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&files, DType::F32, device) }.map_err(
        |e| CheckpointError::Weights {
            path: base.to_path_buf(),
            message: e.to_string(),
        },
    )?;
    VeriSpace::new(cfg, text, stats, vb).map_err(|e| CheckpointError::Weights {
        path: base.to_path_buf(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::prompt::{Layout, Reasoning};
    use crate::model::verispace::tests::stats;
    use candle_core::Tensor;
    use std::collections::HashMap;
    use verispace_common::Action;

    /// LLaVA-1.5-7B's layout scaled down: same modules, names and head structure.
    fn scaled_down(vocab: usize) -> ModelConfig {
        let mut c = ModelConfig::llava_1_5_7b(vocab);
        c.vision.hidden_size = 32;
        c.vision.intermediate_size = 64;
        c.vision.num_hidden_layers = 3;
        c.vision.num_attention_heads = 2;
        c.vision.image_size = 56;
        c.decoder.hidden_size = 64;
        c.decoder.intermediate_size = 128;
        c.decoder.num_hidden_layers = 2;
        c.decoder.num_attention_heads = 4;
        c.decoder.num_key_value_heads = 4;
        c.decoder.max_position_embeddings = 1024;
        c.scene.vision_width = 32;
        c.scene.decoder_width = 64;
        c.scene.seeds = 8;
        c.reasoning = Reasoning::Off;
        c.layout = Layout::Paper;
        c
    }

    #[test]
    fn a_sharded_llava_hf_checkpoint_loads_and_scores_like_the_model_it_came_from() {
        let text = crate::model::text::build_tiny_tokenizer(300).unwrap();
        let cfg = scaled_down(text.vocab_size());
        let (model, vm) =
            crate::model::checkpoint::init(cfg.clone(), text.clone(), stats(), 0, &Device::Cpu)
                .unwrap();
        let dir = std::env::temp_dir().join(format!("verispace-llava-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut shards: [HashMap<String, Tensor>; 3] = Default::default();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let i = if name.starts_with("vision_tower.")
                || name.starts_with("multi_modal_projector.")
            {
                0
            } else if name.starts_with("language_model.") {
                1
            } else {
                2
            };
            shards[i].insert(name.clone(), var.as_tensor().clone());
        }
        assert!(shards[0].contains_key("multi_modal_projector.linear_1.weight"));
        assert!(shards[0].contains_key("vision_tower.vision_model.embeddings.class_embedding"));
        assert!(shards[1].contains_key("language_model.model.layers.1.self_attn.o_proj.weight"));
        assert!(shards[1].contains_key("language_model.lm_head.weight"));
        let names = [
            "model-00001-of-00002.safetensors",
            "model-00002-of-00002.safetensors",
        ];
        let mut weight_map = serde_json::Map::new();
        for (shard, file) in shards[..2].iter().zip(names) {
            candle_core::safetensors::save(shard, dir.join(file)).unwrap();
            for name in shard.keys() {
                weight_map.insert(name.clone(), file.into());
            }
        }
        let index = serde_json::json!({"metadata": {"total_size": 0}, "weight_map": weight_map});
        std::fs::write(dir.join(INDEX), index.to_string()).unwrap();
        let extras = dir.join("verispace.safetensors");
        candle_core::safetensors::save(&shards[2], &extras).unwrap();

        assert_eq!(shard_files(&dir).unwrap().len(), 2);
        let loaded = load(
            &dir,
            &extras,
            cfg.clone(),
            text.clone(),
            stats(),
            &Device::Cpu,
        )
        .unwrap();
        let obs = crate::model::verispace::tests::observation(64, 64);
        let c = [
            Action([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            Action([0.0, -0.01, 0.01, 0.0, 0.1, 0.0, 0.0]),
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

        // A tensor missing from the shards is named.
        let mut first = shards[0].clone();
        first.remove("multi_modal_projector.linear_2.weight");
        candle_core::safetensors::save(&first, dir.join(names[0])).unwrap();
        let err = load(&dir, &extras, cfg, text, stats(), &Device::Cpu)
            .err()
            .expect("refused")
            .to_string();
        assert!(
            err.contains("multi_modal_projector.linear_2.weight"),
            "{err}"
        );
    }
}
