//! The base policy: an OpenVLA-shaped vision-language-action model, the stand-in for a generic
//! VLA on a machine with no downloadable one.
//!
//! Like OpenVLA it sees only the RGB image and the instruction: the vision tower's patch
//! tokens, projected to the decoder's width, one keypoint token, then the prompt `In: What
//! action should the robot take to {instruction}?\nOut:`, then seven action tokens (256 bins
//! per dimension, the last 256 ids of the vocabulary, [`crate::action_tokenizer`]), decoded in
//! parallel from placeholder inputs as OpenVLA-OFT does, or one at a time as OpenVLA does
//! ([`PolicyConfig::parallel_decoding`]). The prompt is padded at its front with spaces to a
//! fixed length so that every instruction puts the action tokens at the same positions, in
//! training and in inference alike. Decoding is restricted to the action tokens, which is what
//! a VLA's action head amounts to.
//!
//! Two further departures from OpenVLA are there to make a policy this small learnable from a
//! few thousand demonstration frames on a CPU; both still read only the image and the
//! instruction:
//! - The image, keypoint and prompt tokens form a prefix that attends in both directions, as
//!   PaliGemma's does (the base of pi0 and pi0-FAST), so the patches can see the instruction.
//! - A spatial-softmax keypoint layer ([`Keypoints`]) summarises where things are in one token,
//!   from which the decoder reads each object's image coordinates with fixed weights instead of
//!   having to learn to search the 64 patches for it (with patch tokens alone, behaviour
//!   cloning had not learnt which way to move sideways).
//!
//! Sampling encodes the image and the prompt once. In parallel decoding the same pass yields
//! all seven distributions, and the `k` samples are drawn from them; in sequential decoding the
//! KV cache is forked for the `k` samples, which then cost seven batched decoding steps.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use verispace_common::action::ACTION_DIM;
use verispace_common::Action;

use crate::action_tokenizer::{ActionStats, ActionTokenizer, BINS};
use crate::decoder::{Decoder, DecoderConfig, KvCache, Mode};
use crate::text::TextTokenizer;
use crate::vision::{Keypoints, Projector, VisionConfig, VisionEncoder};

/// The policy's shape and its action statistics (stored in the checkpoint's `config.json`).
/// Unknown fields are refused: a checkpoint from a newer build must not load into one that
/// would silently run it differently (an older build once decoded a parallel-decoding
/// checkpoint one token after another).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub vision: VisionConfig,
    pub decoder: DecoderConfig,
    /// Channels of the keypoint layer ([`Keypoints`]), which adds one decoder token.
    pub keypoints: usize,
    /// Prompt tokens after padding; longer prompts are refused.
    pub prompt_tokens: usize,
    pub action_stats: ActionStats,
    /// Decode the seven action tokens in parallel, as OpenVLA-OFT does: the positions after
    /// the prefix take a placeholder input instead of the previous dimension's token, so each
    /// dimension is predicted from the image and the instruction alone, all in one pass, and
    /// no dimension is fed the embedding of a token drawn for another (the base policy's
    /// action-token embeddings do not order the bins; see the verifier's value embedding).
    /// `false`, the default, decodes them one after another, as OpenVLA does.
    #[serde(default)]
    pub parallel_decoding: bool,
}

impl PolicyConfig {
    /// The small policy this project trains on the simulator's demonstrations.
    pub fn tiny(vocab_size: usize, action_stats: ActionStats) -> Self {
        PolicyConfig {
            vision: VisionConfig {
                image_size: 128,
                patch_size: 16,
                hidden_size: 64,
                intermediate_size: 128,
                num_hidden_layers: 3,
                num_attention_heads: 2,
            },
            decoder: DecoderConfig::tiny(vocab_size),
            keypoints: 16,
            prompt_tokens: 24,
            action_stats,
            parallel_decoding: false,
        }
    }
}

/// The policy's prompt for `instruction`, OpenVLA's wording.
pub fn prompt(instruction: &str) -> String {
    format!("In: What action should the robot take to {instruction}?\nOut:")
}

/// Why the policy could not act.
#[derive(Debug, thiserror::Error)]
pub enum PolicyModelError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("instruction: its prompt is {got} tokens, the policy takes at most {limit}")]
    PromptTooLong { got: usize, limit: usize },
    #[error("text: {0}")]
    Text(String),
    #[error("actions: {0}")]
    Actions(String),
}

/// An image and instruction, ready for the model.
pub struct PolicyInput {
    /// `[3, S, S]`, normalised.
    pub pixels: Tensor,
    /// Exactly `prompt_tokens` ids.
    pub prompt: Vec<u32>,
}

/// What [`BasePolicy::loss_with_features`] returns.
pub struct BcOutput {
    /// The action tokens' mean cross-entropy.
    pub loss: Tensor,
    /// The fraction of action tokens predicted exactly.
    pub token_accuracy: f32,
    /// The vision tower's patch features, `[batch, patches, vision hidden]`.
    pub patches: Tensor,
    /// The keypoint layer's scores, `[batch, keypoints, patches]` (see [`Keypoints`]).
    pub keypoint_logits: Tensor,
    /// The decoder's final hidden states at the seven positions that predict the action
    /// tokens, `[batch, 7, hidden]`: everything the action is decoded from.
    pub action_context: Tensor,
}

/// A freshly initialised policy to train, with its weights drawn from generators seeded by
/// `seed` (see [`crate::seeded`]): the vision tower starts from sine-cosine position
/// embeddings (see [`crate::vision::sincos_position_embeddings`]).
pub fn init(
    cfg: PolicyConfig,
    text: TextTokenizer,
    seed: u64,
    device: &Device,
) -> std::result::Result<(BasePolicy, candle_nn::VarMap), PolicyModelError> {
    let mut weights = candle_nn::VarMap::new();
    let policy = BasePolicy::new(
        cfg.clone(),
        text,
        crate::seeded::var_builder(&weights, seed, DType::F32, device),
    )?;
    let positions = crate::vision::sincos_position_embeddings(
        cfg.vision.grid(),
        cfg.vision.hidden_size,
        device,
    )?;
    weights.set_one(
        "vision_tower.vision_model.embeddings.position_embedding.weight",
        positions,
    )?;
    Ok((policy, weights))
}

/// The OpenVLA-shaped base policy.
pub struct BasePolicy {
    cfg: PolicyConfig,
    vision: VisionEncoder,
    projector: Projector,
    keypoints: Keypoints,
    decoder: Decoder,
    text: TextTokenizer,
    actions: ActionTokenizer,
    pad_id: u32,
    device: Device,
}

impl BasePolicy {
    /// Builds the policy from `vb` (a `VarMap` to train, or a checkpoint's weights).
    pub fn new(
        cfg: PolicyConfig,
        text: TextTokenizer,
        vb: VarBuilder,
    ) -> std::result::Result<Self, PolicyModelError> {
        if cfg.decoder.vocab_size != text.vocab_size() {
            return Err(PolicyModelError::Text(format!(
                "the decoder has {} ids, the tokenizer {}",
                cfg.decoder.vocab_size,
                text.vocab_size()
            )));
        }
        let actions = ActionTokenizer::new(cfg.action_stats.clone(), cfg.decoder.vocab_size)
            .map_err(|e| PolicyModelError::Actions(e.to_string()))?;
        let pad_id = text
            .encode(" ")
            .map_err(|e| PolicyModelError::Text(e.to_string()))?[0];
        let device = vb.device().clone();
        Ok(BasePolicy {
            vision: VisionEncoder::new(cfg.vision.clone(), vb.pp("vision_tower.vision_model"))?,
            projector: Projector::new(
                cfg.vision.hidden_size,
                cfg.decoder.hidden_size,
                vb.pp("multi_modal_projector"),
            )?,
            keypoints: Keypoints::new(
                &cfg.vision,
                cfg.keypoints,
                cfg.decoder.hidden_size,
                vb.pp("keypoints"),
            )?,
            decoder: Decoder::new(cfg.decoder.clone(), vb.pp("language_model"), None)?,
            cfg,
            text,
            actions,
            pad_id,
            device,
        })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    pub fn action_tokenizer(&self) -> &ActionTokenizer {
        &self.actions
    }

    pub fn text(&self) -> &TextTokenizer {
        &self.text
    }

    /// Resizes and normalises `rgb` and tokenizes the instruction's prompt.
    pub fn input(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        instruction: &str,
    ) -> std::result::Result<PolicyInput, PolicyModelError> {
        let pixels = self
            .vision
            .preprocess(rgb, width, height, &self.device)?
            .squeeze(0)?;
        let mut ids = self
            .text
            .encode(&prompt(instruction))
            .map_err(|e| PolicyModelError::Text(e.to_string()))?;
        let limit = self.cfg.prompt_tokens;
        if ids.len() > limit {
            return Err(PolicyModelError::PromptTooLong {
                got: ids.len(),
                limit,
            });
        }
        let mut prompt = vec![self.pad_id; limit - ids.len()];
        prompt.append(&mut ids);
        Ok(PolicyInput { pixels, prompt })
    }

    /// Image tokens, the keypoint token, then prompt tokens, `[batch, patches + 1 +
    /// prompt_tokens, hidden]`, with the vision tower's patch features they came from,
    /// `[batch, patches, vision hidden]`, and the keypoint scores.
    fn prefix(&self, inputs: &[&PolicyInput], mode: Mode) -> Result<(Tensor, Tensor, Tensor)> {
        let pixels = Tensor::stack(&inputs.iter().map(|i| &i.pixels).collect::<Vec<_>>(), 0)?;
        let patches = self.vision.forward_mode(&pixels, mode)?;
        let image = self.projector.forward(&patches)?;
        let keypoints = self.keypoints.forward(&patches)?;
        let ids: Vec<u32> = inputs
            .iter()
            .flat_map(|i| i.prompt.iter().copied())
            .collect();
        let ids = Tensor::from_vec(ids, (inputs.len(), self.cfg.prompt_tokens), &self.device)?;
        Ok((
            Tensor::cat(&[&image, &keypoints.token, &self.decoder.embed(&ids)?], 1)?,
            patches,
            keypoints.logits,
        ))
    }

    /// Teacher-forced cross-entropy of the seven action tokens of `targets` (token ids,
    /// `[batch, 7]`), and the fraction of them predicted exactly, in training mode.
    pub fn loss(
        &self,
        inputs: &[&PolicyInput],
        targets: &[[u32; ACTION_DIM]],
    ) -> Result<(Tensor, f32)> {
        let out = self.loss_with_features(inputs, targets, 0.0)?;
        Ok((out.loss, out.token_accuracy))
    }

    /// [`Self::loss`] with the features that auxiliary training losses read, all keeping
    /// their gradients. With `label_sigma_bins > 0` each target token's one-hot label is
    /// replaced by a Gaussian over the neighbouring bins with that standard deviation (the
    /// "HL-Gauss" classification loss): a prediction one bin off is then nearly right rather
    /// than as wrong as any other, which lets neighbouring bins share what they learn.
    pub fn loss_with_features(
        &self,
        inputs: &[&PolicyInput],
        targets: &[[u32; ACTION_DIM]],
        label_sigma_bins: f32,
    ) -> Result<BcOutput> {
        let b = inputs.len();
        let (prefix, patches, keypoint_logits) = self.prefix(inputs, Mode::Training)?;
        let flat: Vec<u32> = targets.iter().flat_map(|t| t.iter().copied()).collect();
        let ids = Tensor::from_vec(flat, (b, ACTION_DIM), &self.device)?;
        // The prefix's last position predicts the first token, the six positions after it the
        // others; their inputs are the first six tokens (teacher forcing) or placeholders.
        let inputs = if self.cfg.parallel_decoding {
            self.placeholders(b)?
        } else {
            ids.narrow(1, 0, ACTION_DIM - 1)?
        };
        let embeds = Tensor::cat(&[&prefix, &self.decoder.embed(&inputs)?], 1)?;
        let mut cache = self.decoder.new_cache();
        let out = self.decoder.forward_prefix_lm(
            &embeds,
            &mut cache,
            true,
            Mode::Training,
            prefix.dim(1)?,
        )?;
        let logits = out.logits.expect("asked for logits");
        let start = prefix.dim(1)? - 1;
        let first = self.actions.first_id();
        let action_logits = logits
            .narrow(1, start, ACTION_DIM)?
            .narrow(2, first, BINS)?
            .reshape((b * ACTION_DIM, BINS))?;
        let classes = (ids.to_dtype(DType::I64)? - first as f64)?.reshape(b * ACTION_DIM)?;
        let loss = if label_sigma_bins > 0.0 {
            let labels = gaussian_labels(targets, first, label_sigma_bins);
            let labels = Tensor::from_vec(labels, (b * ACTION_DIM, BINS), &self.device)?;
            let log_p = candle_nn::ops::log_softmax(&action_logits, D::Minus1)?;
            ((log_p * labels)?.sum(D::Minus1)?.mean_all()? * -1.0)?
        } else {
            candle_nn::loss::cross_entropy(&action_logits, &classes)?
        };
        let predicted = action_logits.argmax(D::Minus1)?.to_dtype(DType::I64)?;
        let correct: f32 = predicted
            .eq(&classes)?
            .to_dtype(DType::F32)?
            .mean_all()?
            .to_scalar()?;
        let action_context = out.hidden.narrow(1, start, ACTION_DIM)?;
        Ok(BcOutput {
            loss,
            token_accuracy: correct,
            patches,
            keypoint_logits,
            action_context,
        })
    }

    /// `k` actions for one input, each dimension's token sampled from the policy's
    /// distribution at `temperature` (0 is greedy: the most likely token, every time).
    pub fn sample(
        &self,
        input: &PolicyInput,
        k: usize,
        temperature: f32,
        rng: &mut impl Rng,
    ) -> std::result::Result<Vec<Action>, PolicyModelError> {
        let tokens = if self.cfg.parallel_decoding {
            self.sample_parallel(input, k, temperature, rng)?
        } else {
            self.sample_sequential(input, k, temperature, rng)?
        };
        tokens
            .iter()
            .map(|t| {
                self.actions
                    .decode(t)
                    .map_err(|e| PolicyModelError::Actions(e.to_string()))
            })
            .collect()
    }

    /// The greedy action for `input`: every dimension's most likely token. It draws nothing at
    /// random, so callers on several threads share no generator and get the same action.
    pub fn greedy(&self, input: &PolicyInput) -> std::result::Result<Action, PolicyModelError> {
        // At temperature 0 every token is the argmax and the generator is never drawn from.
        let mut never_drawn = rand::rngs::StdRng::seed_from_u64(0);
        Ok(self.sample(input, 1, 0.0, &mut never_drawn)?.remove(0))
    }

    /// `[batch, 6]` placeholder ids: the inputs of the action positions in parallel decoding.
    fn placeholders(&self, batch: usize) -> Result<Tensor> {
        Tensor::full(self.pad_id, (batch, ACTION_DIM - 1), &self.device)
    }

    /// One inference pass over `input`'s prefix, followed by the six placeholders when
    /// `with_placeholders`: the logits from the prefix's last position on (`[1, 1, vocab]`, or
    /// `[1, 7, vocab]` with the placeholders) and the KV cache.
    fn decode_prefix(
        &self,
        input: &PolicyInput,
        with_placeholders: bool,
    ) -> Result<(Tensor, KvCache)> {
        let (prefix, _, _) = self.prefix(&[input], Mode::Inference)?;
        let prefix_len = prefix.dim(1)?;
        let embeds = if with_placeholders {
            Tensor::cat(&[&prefix, &self.decoder.embed(&self.placeholders(1)?)?], 1)?
        } else {
            prefix
        };
        let mut cache = self.decoder.new_cache();
        let out = self.decoder.forward_prefix_lm(
            &embeds,
            &mut cache,
            true,
            Mode::Inference,
            prefix_len,
        )?;
        let logits = out.logits.expect("asked for logits");
        let rows = logits.dim(1)? - (prefix_len - 1);
        Ok((logits.narrow(1, prefix_len - 1, rows)?, cache))
    }

    /// Parallel decoding: one pass over the prefix and the placeholders gives all seven
    /// distributions, which do not depend on one another, so the `k` samples draw from them
    /// without running the decoder again.
    fn sample_parallel(
        &self,
        input: &PolicyInput,
        k: usize,
        temperature: f32,
        rng: &mut impl Rng,
    ) -> Result<Vec<[u32; ACTION_DIM]>> {
        let (logits, _) = self.decode_prefix(input, true)?;
        let first = self.actions.first_id();
        let rows: Vec<Vec<f32>> = logits.squeeze(0)?.narrow(1, first, BINS)?.to_vec2()?;
        Ok((0..k)
            .map(|_| {
                let mut t = [0u32; ACTION_DIM];
                for (id, row) in t.iter_mut().zip(&rows) {
                    *id = (first + pick(row, temperature, rng)) as u32;
                }
                t
            })
            .collect())
    }

    /// Sequential decoding: the prefix once, its KV cache forked for the `k` samples, then
    /// one batched decoding step per dimension, each fed the tokens just drawn.
    fn sample_sequential(
        &self,
        input: &PolicyInput,
        k: usize,
        temperature: f32,
        rng: &mut impl Rng,
    ) -> Result<Vec<[u32; ACTION_DIM]>> {
        let (logits, cache) = self.decode_prefix(input, false)?;
        let mut logits = logits.squeeze(1)?.repeat((k, 1))?;
        let mut cache: KvCache = cache.expand(k)?;
        let first = self.actions.first_id();
        let mut tokens = vec![[0u32; ACTION_DIM]; k];
        for dim in 0..ACTION_DIM {
            let rows: Vec<Vec<f32>> = logits.narrow(1, first, BINS)?.to_vec2()?;
            let chosen: Vec<u32> = rows
                .iter()
                .map(|row| (first + pick(row, temperature, rng)) as u32)
                .collect();
            for (t, id) in tokens.iter_mut().zip(&chosen) {
                t[dim] = *id;
            }
            if dim + 1 < ACTION_DIM {
                let ids = Tensor::from_vec(chosen, (k, 1), &self.device)?;
                let out = self.decoder.forward(
                    &self.decoder.embed(&ids)?,
                    &mut cache,
                    true,
                    Mode::Inference,
                )?;
                logits = out.logits.expect("asked for logits").squeeze(1)?;
            }
        }
        Ok(tokens)
    }
}

/// Row-major `[targets * 7, BINS]` soft labels: for each target token a Gaussian of
/// `sigma` bins around its bin, truncated to the bins and normalised.
fn gaussian_labels(targets: &[[u32; ACTION_DIM]], first: usize, sigma: f32) -> Vec<f32> {
    let mut out = Vec::with_capacity(targets.len() * ACTION_DIM * BINS);
    for t in targets.iter().flat_map(|t| t.iter()) {
        let centre = (*t as usize - first) as f32;
        let row: Vec<f32> = (0..BINS)
            .map(|j| (-((j as f32 - centre) / sigma).powi(2) / 2.0).exp())
            .collect();
        let sum: f32 = row.iter().sum();
        out.extend(row.iter().map(|v| v / sum));
    }
    out
}

/// An index drawn from `softmax(logits / temperature)`, or the argmax at temperature 0.
fn pick(logits: &[f32], temperature: f32, rng: &mut impl Rng) -> usize {
    let argmax = logits
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)
        .unwrap_or(0);
    if temperature <= 0.0 {
        return argmax;
    }
    let top = logits[argmax];
    let weights: Vec<f32> = logits
        .iter()
        .map(|l| ((l - top) / temperature).exp())
        .collect();
    let total: f32 = weights.iter().sum();
    let mut u = rng.random::<f32>() * total;
    for (i, w) in weights.iter().enumerate() {
        if u < *w {
            return i;
        }
        u -= w;
    }
    argmax
}

/// Version of the policy checkpoint layout.
pub const POLICY_CHECKPOINT_FORMAT: u32 = 1;

/// A policy checkpoint's `config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyCheckpointConfig {
    pub format: u32,
    pub policy: PolicyConfig,
}

/// Why a policy checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum PolicyCheckpointError {
    #[error("policy checkpoint {path}: {message}")]
    Io {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("policy checkpoint {path}: format {got}, this build reads format {POLICY_CHECKPOINT_FORMAT}")]
    Format { path: std::path::PathBuf, got: u32 },
    #[error("policy checkpoint {path}: {source}")]
    Model {
        path: std::path::PathBuf,
        source: PolicyModelError,
    },
}

/// Writes a checkpoint directory: `config.json`, `model.safetensors` (every weight in
/// `weights`) and `tokenizer.json`.
pub fn save_checkpoint(
    dir: &std::path::Path,
    cfg: &PolicyConfig,
    text: &TextTokenizer,
    weights: &candle_nn::VarMap,
) -> std::result::Result<(), PolicyCheckpointError> {
    let io = |message: String| PolicyCheckpointError::Io {
        path: dir.to_path_buf(),
        message,
    };
    std::fs::create_dir_all(dir).map_err(|e| io(e.to_string()))?;
    let config = PolicyCheckpointConfig {
        format: POLICY_CHECKPOINT_FORMAT,
        policy: cfg.clone(),
    };
    let json = serde_json::to_string_pretty(&config).map_err(|e| io(e.to_string()))?;
    std::fs::write(dir.join("config.json"), json + "\n").map_err(|e| io(e.to_string()))?;
    let tokenizer = text.to_json().map_err(|e| io(e.to_string()))?;
    std::fs::write(dir.join("tokenizer.json"), tokenizer + "\n").map_err(|e| io(e.to_string()))?;
    weights
        .save(dir.join("model.safetensors"))
        .map_err(|e| io(format!("model.safetensors: {e}")))
}

/// Reads a checkpoint's `config.json`.
pub fn read_checkpoint_config(
    dir: &std::path::Path,
) -> std::result::Result<PolicyConfig, PolicyCheckpointError> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| PolicyCheckpointError::Io {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let config: PolicyCheckpointConfig =
        serde_json::from_str(&text).map_err(|e| PolicyCheckpointError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
    if config.format != POLICY_CHECKPOINT_FORMAT {
        return Err(PolicyCheckpointError::Format {
            path,
            got: config.format,
        });
    }
    Ok(config.policy)
}

/// Loads a checkpoint directory for inference. Every tensor the model needs must be present
/// with its shape, or the error names it.
pub fn load_checkpoint(
    dir: &std::path::Path,
    device: &Device,
) -> std::result::Result<BasePolicy, PolicyCheckpointError> {
    let cfg = read_checkpoint_config(dir)?;
    let model_err = |source: PolicyModelError| PolicyCheckpointError::Model {
        path: dir.to_path_buf(),
        source,
    };
    let text = TextTokenizer::from_file(&dir.join("tokenizer.json"), true)
        .map_err(|e| model_err(PolicyModelError::Text(e.to_string())))?;
    let weights = dir.join("model.safetensors");
    // Safety: the file is mapped read-only and not modified while the policy is alive.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, device) }
        .map_err(|e| model_err(e.into()))?;
    BasePolicy::new(cfg, text, vb).map_err(model_err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::{Optimizer, VarMap};
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    fn text() -> TextTokenizer {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny/tokenizer.json");
        TextTokenizer::from_file(&path, true).unwrap()
    }

    fn stats() -> ActionStats {
        ActionStats {
            q01: [-0.03, -0.03, -0.03, -0.2, -0.2, -0.25, 0.0],
            q99: [0.03, 0.03, 0.03, 0.2, 0.2, 0.25, 1.0],
            mask: [true, true, true, true, true, true, false],
        }
    }

    /// A policy small enough for unit tests, with the tiny configuration's layout.
    fn small() -> (BasePolicy, VarMap) {
        small_with(true)
    }

    fn small_with(parallel_decoding: bool) -> (BasePolicy, VarMap) {
        let text = text();
        let mut cfg = PolicyConfig::tiny(text.vocab_size(), stats());
        cfg.parallel_decoding = parallel_decoding;
        cfg.vision.image_size = 32;
        cfg.vision.patch_size = 8;
        cfg.decoder.hidden_size = 32;
        cfg.decoder.intermediate_size = 64;
        let vm = VarMap::new();
        let policy = BasePolicy::new(
            cfg,
            text,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        (policy, vm)
    }

    fn image(seed: u8) -> Vec<u8> {
        (0..48 * 40 * 3)
            .map(|i| ((i * 31) as u8).wrapping_add(seed))
            .collect()
    }

    #[test]
    fn sampling_gives_k_actions_and_temperature_zero_is_greedy() {
        for parallel in [true, false] {
            sampling_gives_k_actions_and_temperature_zero_is_greedy_with(parallel);
        }
    }

    fn sampling_gives_k_actions_and_temperature_zero_is_greedy_with(parallel: bool) {
        let (policy, _vm) = small_with(parallel);
        let input = policy
            .input(&image(0), 48, 40, "put carrot on plate")
            .unwrap();
        assert_eq!(input.prompt.len(), policy.config().prompt_tokens);
        let mut rng = StdRng::seed_from_u64(1);
        let greedy = policy.sample(&input, 5, 0.0, &mut rng).unwrap();
        assert_eq!(greedy.len(), 5);
        assert!(
            greedy.iter().all(|a| *a == greedy[0]),
            "greedy samples agree"
        );
        let again = policy
            .sample(&input, 1, 0.0, &mut StdRng::seed_from_u64(99))
            .unwrap();
        assert_eq!(
            again[0], greedy[0],
            "greedy is repeatable whatever the seed"
        );
        for a in &greedy {
            // Normalised dimensions decode into [q01, q99]; the gripper, not normalised, into
            // the bins' own [-1, 1].
            for d in 0..ACTION_DIM - 1 {
                assert!(a.0[d] >= stats().q01[d] - 1e-6 && a.0[d] <= stats().q99[d] + 1e-6);
            }
            assert!(a.0[ACTION_DIM - 1].abs() <= 1.0);
        }
        let spread = |t: f32| {
            let s = policy
                .sample(&input, 32, t, &mut StdRng::seed_from_u64(2))
                .unwrap();
            let distinct: std::collections::HashSet<_> =
                s.iter().map(|a| a.0.map(f32::to_bits)).collect();
            distinct.len()
        };
        assert!(
            spread(0.1) < spread(2.0),
            "a higher temperature spreads the samples"
        );
        assert!(spread(2.0) > 16);
    }

    #[test]
    fn parallel_decoding_predicts_each_dimension_without_the_tokens_before_it() {
        let targets = |policy: &BasePolicy| {
            [-0.03f32, 0.02].map(|dx| {
                policy
                    .action_tokenizer()
                    .encode(&Action([dx, 0.01, -0.02, 0.0, 0.0, 0.1, 1.0]))
            })
        };
        // The hidden states that predict the seven tokens, for two targets that differ in
        // their first dimension only.
        let contexts = |policy: &BasePolicy| {
            let input = policy
                .input(&image(5), 48, 40, "put carrot on plate")
                .unwrap();
            targets(policy).map(|t| {
                policy
                    .loss_with_features(&[&input], &[t], 0.0)
                    .unwrap()
                    .action_context
            })
        };
        let difference = |[a, b]: [Tensor; 2]| -> f32 {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        let (parallel, _vm) = small_with(true);
        assert_eq!(difference(contexts(&parallel)), 0.0);
        let (sequential, _vm) = small_with(false);
        assert!(difference(contexts(&sequential)) > 0.0);
    }

    #[test]
    fn gaussian_labels_peak_at_the_target_and_sum_to_one() {
        let first = 10;
        let labels = gaussian_labels(
            &[[first as u32 + 100, first as u32, 10, 11, 12, 13, 14]],
            first,
            3.0,
        );
        assert_eq!(labels.len(), ACTION_DIM * BINS);
        for row in labels.chunks(BINS) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        let row = &labels[..BINS];
        let peak = row
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        assert_eq!(peak, 100);
        assert!((row[97] - row[103]).abs() < 1e-7 && row[97] < row[100]);
        // At the edge the truncated Gaussian still peaks on the edge bin.
        assert!(labels[BINS] > labels[BINS + 1]);
    }

    #[test]
    fn a_prompt_that_does_not_fit_is_refused() {
        let (policy, _vm) = small();
        let long = "put the carrot ".repeat(20);
        let err = policy
            .input(&image(0), 48, 40, &long)
            .err()
            .expect("refused");
        assert!(
            matches!(err, PolicyModelError::PromptTooLong { limit: 24, .. }),
            "{err}"
        );
    }

    #[test]
    fn behaviour_cloning_reaches_every_weight_and_fits_a_batch() {
        for parallel in [true, false] {
            behaviour_cloning_reaches_every_weight_and_fits_a_batch_with(parallel);
        }
    }

    fn behaviour_cloning_reaches_every_weight_and_fits_a_batch_with(parallel: bool) {
        let (policy, vm) = small_with(parallel);
        let a = policy
            .input(&image(0), 48, 40, "put carrot on plate")
            .unwrap();
        let b = policy
            .input(&image(90), 48, 40, "put carrot on plate")
            .unwrap();
        let targets = [
            policy
                .action_tokenizer()
                .encode(&Action([0.03, -0.01, 0.0, 0.0, 0.0, 0.1, 1.0])),
            policy
                .action_tokenizer()
                .encode(&Action([-0.02, 0.02, -0.03, 0.0, 0.0, -0.2, 0.0])),
        ];
        let (loss, _) = policy.loss(&[&a, &b], &targets).unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(norm > 0.0, "{name}: zero gradient");
        }
        let mut opt = candle_nn::AdamW::new(
            vm.all_vars(),
            candle_nn::ParamsAdamW {
                lr: 3e-3,
                ..Default::default()
            },
        )
        .unwrap();
        let first: f32 = loss.to_scalar().unwrap();
        let mut accuracy = 0.0;
        for _ in 0..60 {
            let (loss, acc) = policy.loss(&[&a, &b], &targets).unwrap();
            opt.backward_step(&loss).unwrap();
            accuracy = acc;
        }
        let (last, _) = policy.loss(&[&a, &b], &targets).unwrap();
        let last: f32 = last.to_scalar().unwrap();
        assert!(last < first * 0.2, "loss {first} -> {last}");
        assert_eq!(accuracy, 1.0, "the batch is memorised");
        let greedy = policy
            .sample(&a, 1, 0.0, &mut StdRng::seed_from_u64(0))
            .unwrap()[0];
        assert_eq!(
            greedy,
            policy.action_tokenizer().decode(&targets[0]).unwrap()
        );
    }

    #[test]
    fn checkpoints_round_trip() {
        let (policy, vm) = small();
        let dir = std::env::temp_dir().join(format!("verispace-policy-{}", std::process::id()));
        save_checkpoint(&dir, policy.config(), policy.text(), &vm).unwrap();
        let back = load_checkpoint(&dir, &Device::Cpu).unwrap();
        assert_eq!(back.config(), policy.config());
        let input = policy
            .input(&image(3), 48, 40, "put carrot on plate")
            .unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        assert_eq!(
            back.sample(&input, 4, 1.0, &mut rng.clone()).unwrap(),
            policy.sample(&input, 4, 1.0, &mut rng).unwrap()
        );
        // A field this build does not know is refused, not ignored.
        let config_path = dir.join("config.json");
        let written = std::fs::read_to_string(&config_path).unwrap();
        let mut json: serde_json::Value = serde_json::from_str(&written).unwrap();
        json["policy"]["decoding_from_the_future"] = serde_json::json!(true);
        std::fs::write(&config_path, json.to_string()).unwrap();
        let err = read_checkpoint_config(&dir).err().expect("refused");
        assert!(
            err.to_string().contains("decoding_from_the_future"),
            "{err}"
        );
        std::fs::write(&config_path, written).unwrap();
        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        assert!(load_checkpoint(&dir, &Device::Cpu).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
