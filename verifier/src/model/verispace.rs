//! The VeriSpace verifier assembled: CLIP patch tokens and the back-projected depth go
//! through the 3D scene encoding, the prompt is laid out around the scene tokens and the
//! candidate's action tokens (which can also carry the 3D point the candidate sends the
//! gripper to, [`ModelConfig::action_point`], the observed gripper opening,
//! [`ModelConfig::gripper_state`], and the height of that point above the surface under it,
//! [`ModelConfig::surface_gap`]), a Llama-style decoder reads it, and the reward
//! head scores the hidden state at the final "The quality score of the robot action is"
//! position (and optionally the action tokens', [`ModelConfig::reward_reads_action`]).
//!
//! Scoring is split the way serving needs it: [`VeriSpace::encode_prefix`] runs everything
//! the candidates share (scene, instruction, and in the shared-reasoning layout the grounding
//! and spatial-relation reasoning) once and keeps the KV cache; [`VeriSpace::score`]
//! continues that cache with all `k` candidates as one batch.
//!
//! Weight names follow llava-hf: `vision_tower.vision_model.*`, `multi_modal_projector.*`,
//! `language_model.*`; VeriSpace's own modules live under `scene.*` and `reward_head.*`, and
//! LoRA adapters under `adapters.language_model.*`; the learned embedding of the candidates'
//! action values ([`super::action`]) under `action_values.*`, that of the gripper
//! opening under `robot_state.*`, the base policy's keypoint layer under `keypoints.*`, the
//! embedding of its keypoints in 3D under `keypoints_3d.*` ([`ModelConfig::keypoints`]) and
//! the surface-gap embedding under `surface_gap.*`.

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use verispace_common::action::ACTION_DIM;
use verispace_common::{Action, Observation, RobotState};
use verispace_nn::action_tokenizer::{ActionStats, ActionTokenizer};
use verispace_nn::decoder::{Decoder, DecoderConfig, KvCache, Mode};
use verispace_nn::lora::LoraConfig;
use verispace_nn::vision::{Keypoints, Projector, VisionConfig, VisionEncoder};

use super::action::ActionValueEncoder;
use super::geometry::{
    back_project, patch_points, surface_height_below, DepthRange, PatchPoints, PointMap,
};
use super::objective::reasoning_cross_entropy;
use super::objective::RewardHead;
use super::prompt::{self, Layout, Reasoning, ReasoningTargets, Segment};
use super::scene::{Aggregation, SceneConfig, SceneEncoder};
use super::text::TextTokenizer;

/// Prefixes of the weights that fine-tuning updates: the 3D modules, the projector, the LoRA
/// adapters, the reward head, the action-value embedding, the gripper-state embedding, the
/// 3D keypoint embedding and the surface-gap embedding. The vision tower, the keypoint layer
/// and the decoder's own weights stay frozen.
pub const TRAINED: [&str; 8] = [
    "scene.",
    "multi_modal_projector.",
    "adapters.",
    "reward_head.",
    "action_values.",
    "robot_state.",
    "keypoints_3d.",
    "surface_gap.",
];

/// Metres per unit of the 3D keypoint embedding's inputs: the tabletop's offsets are tenths
/// of a metre.
const KEYPOINT_SCALE_M: f32 = 0.1;

/// How far (metres, horizontally) from a point the surface under it is looked for: about the
/// half-width of a grasped object.
const SURFACE_RADIUS_M: f32 = 0.02;
/// How far below the end effector (metres) the surface under it must lie. The camera sees the
/// gripper's own fingers around the end effector, and they reach a few millimetres below it;
/// anything higher would be the gripper rather than what lies under it.
const SURFACE_CLEARANCE_M: f32 = 0.01;
/// The gap (metres) given where no surface is measured, and the most any gap counts for.
const SURFACE_GAP_CAP_M: f32 = 0.3;
/// Metres per unit of the surface-gap features: centimetres decide a grasp.
const SURFACE_SCALE_M: f32 = 0.05;
/// Inputs of the surface-gap embedding (see [`surface_features`]).
const SURFACE_FEATURES: usize = 5;

/// Everything that fixes the model's shape and behaviour; stored with every checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// `tiny` or `llava-1.5-7b`, for people.
    pub name: String,
    pub vision: VisionConfig,
    pub decoder: DecoderConfig,
    pub scene: SceneConfig,
    /// Hidden width of the reward head.
    pub reward_hidden: usize,
    /// Depth outside this range (metres) is masked.
    pub depth_min_m: f32,
    pub depth_max_m: f32,
    /// `false` is the `no-depth` ablation: RGB only, no 3D anywhere.
    pub use_depth: bool,
    pub reasoning: Reasoning,
    pub layout: Layout,
    /// Most tokens generated per reasoning segment in `generate` mode.
    pub reasoning_budget: usize,
    /// Octaves of the sine-cosine features of each action token's value that a learned layer
    /// adds to the token's embedding ([`ActionValueEncoder`]); 0 leaves the embeddings as the
    /// decoder has them (checkpoints written before the encoder existed).
    #[serde(default)]
    pub action_value_frequencies: usize,
    /// Whether the reward head reads, beside the score position's hidden state, the mean of
    /// the candidate's seven action-token hidden states. The score position sits after a
    /// prefix of hundreds of tokens, so at the start of training its attention gives the seven
    /// action tokens a few percent of its weight, every candidate's score is nearly the same,
    /// and the Bradley-Terry loss sits at ln 2 for hundreds of steps or for good. The action
    /// positions carry the candidate in their residual stream and have attended to the whole
    /// scene, so the head sees the candidate from the first step. `false` is the paper's
    /// head.
    #[serde(default)]
    pub reward_reads_action: bool,
    /// Whether each candidate's action tokens also carry the point its translation sends the
    /// gripper to (the observed end-effector position plus `dx, dy, dz`, in the robot base
    /// frame), embedded by the same `proj(MLP(gamma(P)))` as the scene's geometry tokens, so
    /// that the decoder can compare where the candidate goes with where the scene's surfaces
    /// are in one embedding space. Needs depth and D3SE, whose position encoding it shares.
    #[serde(default)]
    pub action_point: bool,
    /// Whether each candidate's action tokens also carry the observed gripper opening (a
    /// learned linear embedding of it), so that a close command can be judged against whether
    /// the gripper already holds something: while carrying, the expert's gripper stays closed,
    /// so without the state "closed is good" is what most training steps teach.
    #[serde(default)]
    pub gripper_state: bool,
    /// Channels of the base policy's spatial-softmax keypoint layer (`nn::vision::Keypoints`,
    /// taken from the policy with its weights and kept frozen) whose token follows the scene
    /// tokens, as it follows the image in the policy: the decoder the verifier starts from was
    /// trained to read each object's image position from it. With depth, a second token
    /// embeds each channel's heat map applied to the patches' back-projected points (where in
    /// the robot base frame each thing the policy points at is), relative to the observed end
    /// effector, with the end effector's position and the gripper opening: the 3D version of
    /// what the policy acts on. 0 (the default, and every checkpoint before it) has neither.
    #[serde(default)]
    pub keypoints: usize,
    /// Whether each candidate's action tokens also carry, from the full-resolution depth map,
    /// how high the point its translation sends the gripper to lies above the highest surface
    /// under it, and how high the end effector lies now (see [`surface_features`]), through a
    /// learned MLP. The scene encoding keeps one point per patch, several centimetres apart
    /// on the tiny config's grid, too coarse to tell a gripper that has reached an object's
    /// height from one a few centimetres above it; this reads the depth at the candidate's own
    /// target. Needs depth.
    #[serde(default)]
    pub surface_gap: bool,
}

impl ModelConfig {
    /// The CPU configuration: the base policy's small ViT (128 px, an 8x8 patch grid) and
    /// two-layer decoder, since the trained verifier starts from the policy's weights, with the
    /// paper's token layout (one geometry token per patch, GLA seeds for half the patches, the
    /// full prompt).
    pub fn tiny(vocab_size: usize) -> Self {
        let vision = VisionConfig {
            image_size: 128,
            patch_size: 16,
            hidden_size: 64,
            intermediate_size: 128,
            num_hidden_layers: 3,
            num_attention_heads: 2,
        };
        let decoder = DecoderConfig {
            lora: Some(LoraConfig {
                rank: 16,
                alpha: 32.0,
            }),
            ..DecoderConfig::tiny(vocab_size)
        };
        let scene = SceneConfig {
            vision_width: vision.hidden_size,
            decoder_width: decoder.hidden_size,
            pe_frequencies: 6,
            pe_wavelength_m: 2.0,
            pe_hidden: 64,
            seeds: 32,
            radius_m: 0.08,
            max_neighbours: 16,
            kernel_hidden: 16,
            voxel_m: 0.05,
            aggregation: Aggregation::Gla,
            d3se: true,
            sub_points: 1,
            residual: false,
        };
        ModelConfig {
            name: "tiny".into(),
            vision,
            decoder,
            scene,
            reward_hidden: 64,
            depth_min_m: 0.05,
            depth_max_m: 3.0,
            use_depth: true,
            reasoning: Reasoning::Prompted,
            layout: Layout::SharedReasoning,
            reasoning_budget: 48,
            action_value_frequencies: 6,
            reward_reads_action: false,
            action_point: false,
            gripper_state: false,
            keypoints: 0,
            surface_gap: false,
        }
    }

    /// LLaVA-1.5-7B's backbone (CLIP ViT-L/14-336, Vicuna-7B with llava-hf's 32064-id
    /// vocabulary) with the paper's VeriSpace modules and LoRA `r = 512`, `alpha = 128`.
    pub fn llava_1_5_7b(vocab_size: usize) -> Self {
        let vision = VisionConfig::vit_large_patch14_336();
        let decoder = DecoderConfig {
            vocab_size,
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: 32,
            rms_norm_eps: 1e-5,
            rope_theta: 10000.0,
            max_position_embeddings: 4096,
            lora: Some(LoraConfig {
                rank: 512,
                alpha: 128.0,
            }),
            lora_mlp: false,
        };
        let scene = SceneConfig {
            vision_width: vision.hidden_size,
            decoder_width: decoder.hidden_size,
            pe_frequencies: 10,
            pe_wavelength_m: 4.0,
            pe_hidden: 1024,
            seeds: 256,
            radius_m: 0.05,
            max_neighbours: 32,
            kernel_hidden: 64,
            voxel_m: 0.03,
            aggregation: Aggregation::Gla,
            d3se: true,
            sub_points: 1,
            residual: false,
        };
        ModelConfig {
            name: "llava-1.5-7b".into(),
            vision,
            decoder,
            scene,
            reward_hidden: 1024,
            depth_min_m: 0.05,
            depth_max_m: 3.0,
            use_depth: true,
            reasoning: Reasoning::Generate,
            layout: Layout::Paper,
            reasoning_budget: 256,
            action_value_frequencies: 6,
            reward_reads_action: false,
            action_point: false,
            gripper_state: false,
            keypoints: 0,
            surface_gap: false,
        }
    }

    /// Checks that the parts fit together.
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.scene.vision_width != self.vision.hidden_size {
            return Err(format!(
                "scene.vision_width {} differs from vision.hidden_size {}",
                self.scene.vision_width, self.vision.hidden_size
            ));
        }
        if self.scene.decoder_width != self.decoder.hidden_size {
            return Err(format!(
                "scene.decoder_width {} differs from decoder.hidden_size {}",
                self.scene.decoder_width, self.decoder.hidden_size
            ));
        }
        if self.vision.image_size % self.vision.patch_size != 0 {
            return Err("vision.image_size must be a multiple of vision.patch_size".into());
        }
        if self.scene.sub_points == 0 {
            return Err("scene.sub_points must be at least 1 (1 is one point per patch)".into());
        }
        if self.action_point && !(self.use_depth && self.scene.d3se) {
            return Err("action_point needs use_depth and scene.d3se (it embeds the point with D3SE's position encoding)".into());
        }
        if self.surface_gap && !self.use_depth {
            return Err("surface_gap needs use_depth (it reads the depth map)".into());
        }
        Ok(())
    }
}

/// What [`VeriSpace::run_shared`] computed.
struct SharedRun {
    reasoning: Option<Vec<String>>,
    hidden: Tensor,
    first_hidden: Tensor,
}

/// The candidate-independent state of one observation.
#[derive(Clone)]
pub struct Prefix {
    cache: KvCache,
    /// The instruction the prompt was built from; the candidate part repeats its layout.
    instruction: String,
    /// Reasoning generated in the shared prefix (shared-reasoning layout, `generate` mode).
    pub reasoning: Option<String>,
    /// The observed robot state: the end effector's position, where the candidates'
    /// translations start, and the gripper opening.
    state: RobotState,
    /// The depth map's measured points in the base frame, where the configuration reads the
    /// surface under each candidate ([`ModelConfig::surface_gap`]).
    surface: Option<std::sync::Arc<Vec<[f32; 3]>>>,
}

/// Scores and, in `generate` mode, each candidate's reasoning.
#[derive(Clone, Debug)]
pub struct ModelScores {
    pub scores: Vec<f32>,
    pub reasoning: Option<Vec<String>>,
}

/// What [`VeriSpace::forward_train`] returns.
pub struct TrainOutput {
    /// `[k]` scores.
    pub scores: Tensor,
    /// The mean cross-entropy of the reasoning targets' tokens, when they were given.
    pub reasoning_loss: Option<Tensor>,
    /// `[k, hidden]`: the mean hidden state of each candidate's action tokens (what a reward
    /// head that reads the action sees), for training-only auxiliary heads.
    pub action_hidden: Tensor,
}

/// The assembled verifier.
pub struct VeriSpace {
    cfg: ModelConfig,
    vision: VisionEncoder,
    scene: SceneEncoder,
    projector: Projector,
    decoder: Decoder,
    head: RewardHead,
    action_values: Option<ActionValueEncoder>,
    gripper_state: Option<candle_nn::Linear>,
    keypoints: Option<Keypoints>,
    /// The 3D keypoint token's two layers.
    keypoints_3d: Option<(candle_nn::Linear, candle_nn::Linear)>,
    /// The surface-gap embedding's two layers.
    surface_gap: Option<(candle_nn::Linear, candle_nn::Linear)>,
    text: TextTokenizer,
    actions: ActionTokenizer,
    device: Device,
}

impl VeriSpace {
    /// Builds the model from `vb` (a checkpoint, or a `VarMap` for fresh weights).
    pub fn new(
        cfg: ModelConfig,
        text: TextTokenizer,
        stats: ActionStats,
        vb: VarBuilder,
    ) -> Result<Self> {
        cfg.check().map_err(candle_core::Error::msg)?;
        if text.vocab_size() != cfg.decoder.vocab_size {
            candle_core::bail!(
                "the tokenizer has {} ids but decoder.vocab_size is {}",
                text.vocab_size(),
                cfg.decoder.vocab_size
            );
        }
        let actions =
            ActionTokenizer::new(stats, cfg.decoder.vocab_size).map_err(candle_core::Error::msg)?;
        let device = vb.device().clone();
        Ok(VeriSpace {
            vision: VisionEncoder::new(
                cfg.vision.clone(),
                vb.pp("vision_tower").pp("vision_model"),
            )?,
            scene: SceneEncoder::new(cfg.scene.clone(), vb.pp("scene"))?,
            projector: Projector::new(
                cfg.vision.hidden_size,
                cfg.decoder.hidden_size,
                vb.pp("multi_modal_projector"),
            )?,
            decoder: Decoder::new(
                cfg.decoder.clone(),
                vb.pp("language_model"),
                Some(vb.pp("adapters").pp("language_model")),
            )?,
            head: RewardHead::new(
                cfg.decoder.hidden_size * if cfg.reward_reads_action { 2 } else { 1 },
                cfg.reward_hidden,
                vb.pp("reward_head"),
            )?,
            action_values: (cfg.action_value_frequencies > 0)
                .then(|| {
                    ActionValueEncoder::new(
                        cfg.action_value_frequencies,
                        cfg.decoder.hidden_size,
                        vb.pp("action_values"),
                    )
                })
                .transpose()?,
            gripper_state: cfg
                .gripper_state
                .then(|| {
                    candle_nn::linear(1, cfg.decoder.hidden_size, vb.pp("robot_state.gripper"))
                })
                .transpose()?,
            keypoints: (cfg.keypoints > 0)
                .then(|| {
                    Keypoints::new(
                        &cfg.vision,
                        cfg.keypoints,
                        cfg.decoder.hidden_size,
                        vb.pp("keypoints"),
                    )
                })
                .transpose()?,
            keypoints_3d: (cfg.keypoints > 0 && cfg.use_depth)
                .then(|| -> Result<_> {
                    let vb = vb.pp("keypoints_3d");
                    let h = cfg.decoder.hidden_size;
                    Ok((
                        candle_nn::linear(3 * cfg.keypoints + 4, h, vb.pp("mlp_1"))?,
                        candle_nn::linear(h, h, vb.pp("mlp_2"))?,
                    ))
                })
                .transpose()?,
            surface_gap: cfg
                .surface_gap
                .then(|| -> Result<_> {
                    let vb = vb.pp("surface_gap");
                    let h = cfg.decoder.hidden_size;
                    Ok((
                        candle_nn::linear(SURFACE_FEATURES, h, vb.pp("mlp_1"))?,
                        candle_nn::linear(h, h, vb.pp("mlp_2"))?,
                    ))
                })
                .transpose()?,
            text,
            actions,
            device,
            cfg,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    fn embed_ids(&self, ids: &[u32], batch: usize) -> Result<Tensor> {
        let t = Tensor::from_vec(ids.to_vec(), (1, ids.len()), &self.device)?;
        let e = self.decoder.embed(&t)?;
        if batch == 1 {
            Ok(e)
        } else {
            e.repeat((batch, 1, 1))
        }
    }

    fn embed_text(&self, text: &str, batch: usize) -> Result<Tensor> {
        let ids = self.text.encode(text).map_err(candle_core::Error::msg)?;
        self.embed_ids(&ids, batch)
    }

    /// The candidates' action tokens embedded, `[k, 7, hidden]`: the decoder's embeddings of
    /// their ids, plus the learned embedding of their values where the model has one, plus
    /// the embedding of the point each sends the gripper to from the observed end-effector
    /// position, of the observed gripper opening and of the surface gaps where the
    /// configuration asks for them (`surface` holds the depth map's measured points then).
    fn candidate_embeds(
        &self,
        candidates: &[Action],
        state: &RobotState,
        surface: Option<&[[f32; 3]]>,
    ) -> Result<Tensor> {
        let ee_position = state.ee_position;
        let k = candidates.len();
        let tokens: Vec<[u32; ACTION_DIM]> =
            candidates.iter().map(|a| self.actions.encode(a)).collect();
        let ids = tokens.iter().flatten().copied().collect();
        let mut embeds =
            self.decoder
                .embed(&Tensor::from_vec(ids, (k, ACTION_DIM), &self.device)?)?;
        if let Some(enc) = &self.action_values {
            embeds = (embeds + enc.forward(&self.actions, &tokens, &self.device)?)?;
        }
        if self.cfg.action_point {
            let targets: Vec<f32> = candidates
                .iter()
                .flat_map(|a| (0..3).map(move |d| ee_position[d] + a.0[d]))
                .collect();
            let points = Tensor::from_vec(targets, (k, 3), &self.device)?;
            let point = self
                .scene
                .embed_points(&points)?
                .expect("the configuration check requires D3SE for the action point");
            embeds = embeds.broadcast_add(&point.unsqueeze(1)?)?;
        }
        if let Some(gripper) = &self.gripper_state {
            let opening = Tensor::from_vec(vec![state.gripper], (1, 1), &self.device)?;
            embeds = embeds.broadcast_add(&gripper.forward(&opening)?.unsqueeze(0)?)?;
        }
        if let Some((mlp_1, mlp_2)) = &self.surface_gap {
            let points = surface.expect("the surface gap reads the measured points");
            // The gap under the end effector now is every candidate's: one scan of the points.
            let now = surface_gap_under_gripper(points, ee_position);
            let features: Vec<f32> = candidates
                .iter()
                .flat_map(|a| surface_features(points, ee_position, [a.0[0], a.0[1], a.0[2]], now))
                .collect();
            let features = Tensor::from_vec(features, (k, SURFACE_FEATURES), &self.device)?;
            let gap = mlp_2.forward(&mlp_1.forward(&features)?.gelu()?)?;
            embeds = embeds.broadcast_add(&gap.unsqueeze(1)?)?;
        }
        Ok(embeds)
    }

    /// The observation's depth back-projected into the base frame, masked to the configured
    /// depth range.
    fn point_map(&self, obs: &Observation) -> PointMap {
        let cam = &obs.camera;
        let range = DepthRange {
            min_m: self.cfg.depth_min_m,
            max_m: self.cfg.depth_max_m,
        };
        back_project(
            &cam.depth.metres(),
            cam.width as usize,
            cam.height as usize,
            &cam.intrinsics,
            &cam.extrinsics,
            range,
        )
    }

    /// The measured points the surface gaps read, where the configuration has them.
    fn surface_points(&self, obs: &Observation) -> Option<Vec<[f32; 3]>> {
        self.cfg.surface_gap.then(|| {
            let map = self.point_map(obs);
            map.points
                .iter()
                .zip(&map.valid)
                .filter(|(_, &valid)| valid)
                .map(|(p, _)| *p)
                .collect()
        })
    }

    /// Geometry tokens, projected aggregated visual tokens, then, where the configuration has
    /// them, the keypoint token and the 3D keypoint token, `[1, n, hidden]`.
    ///
    /// `mode` is the vision tower's: training needs its composite kernels only when the
    /// tower itself is trained, but they give the same values either way.
    fn scene_embeds(&self, obs: &Observation, mode: Mode) -> Result<Tensor> {
        let cam = &obs.camera;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let pixels = self.vision.preprocess(&cam.rgb, w, h, &self.device)?;
        let tokens = self.vision.forward_mode(&pixels, mode)?.squeeze(0)?;
        let patches = if self.cfg.use_depth {
            let grid = self.cfg.vision.grid();
            // The finest point grid the scene encoding reads: the patches', or their
            // sub-cells' (`sub_points`, at least 1 by the configuration check).
            let s = self.cfg.scene.sub_points;
            if w < grid * s || h < grid * s {
                candle_core::bail!(
                    "a {w}x{h} image is smaller than the {0}x{0} point grid ({grid}x{grid} patches, {s}x{s} points each)",
                    grid * s
                );
            }
            let map = self.point_map(obs);
            let sub = (s > 1).then(|| patch_points(&map, grid * s, grid * s));
            Some((patch_points(&map, grid, grid), sub))
        } else {
            None
        };
        let scene = match &patches {
            Some((patches, sub)) => self.scene.forward(&tokens, Some(patches), sub.as_ref())?,
            None => self.scene.forward(&tokens, None, None)?,
        };
        let mut all = vec![self.projector.forward(&scene.visual)?];
        if let Some(g) = scene.geometry {
            all.insert(0, g);
        }
        if let Some(keypoints) = &self.keypoints {
            let out = keypoints.forward(&tokens.unsqueeze(0)?)?;
            all.push(out.token.squeeze(0)?);
            if let (Some(layers), Some((points, _))) = (&self.keypoints_3d, &patches) {
                all.push(self.keypoints_3d_token(layers, &out.logits, points, &obs.state)?);
            }
        }
        Tensor::cat(&all, 0)?.unsqueeze(0)
    }

    /// The 3D keypoint token, `[1, hidden]`: each channel's heat map, renormalised over the
    /// patches with valid depth, weights the patches' points into one point per channel,
    /// which enters relative to the end effector, beside the end effector's position and the
    /// gripper opening. A channel whose map has no valid patch gives the end effector itself.
    fn keypoints_3d_token(
        &self,
        (mlp_1, mlp_2): &(candle_nn::Linear, candle_nn::Linear),
        logits: &Tensor,
        points: &PatchPoints,
        state: &RobotState,
    ) -> Result<Tensor> {
        let n = points.points.len();
        let ee = state.ee_position;
        // Without any valid patch nothing is masked: every point is then the end effector.
        let any_valid = points.valid.iter().any(|&v| v);
        let mut flat = Vec::with_capacity(3 * n);
        let mut mask = Vec::with_capacity(n);
        for (p, &valid) in points.points.iter().zip(&points.valid) {
            flat.extend(if valid { *p } else { ee });
            mask.push(if valid || !any_valid {
                0.0
            } else {
                f32::NEG_INFINITY
            });
        }
        let mask = Tensor::from_vec(mask, (1, 1, n), &self.device)?;
        let probs = candle_nn::ops::softmax(&logits.broadcast_add(&mask)?, D::Minus1)?;
        let located = probs
            .squeeze(0)?
            .matmul(&Tensor::from_vec(flat, (n, 3), &self.device)?)?;
        let ee_t = Tensor::from_vec(ee.to_vec(), (1, 3), &self.device)?;
        let relative = (located.broadcast_sub(&ee_t)? / KEYPOINT_SCALE_M as f64)?.flatten_all()?;
        let robot = Tensor::from_vec(
            vec![
                ee[0] / KEYPOINT_SCALE_M,
                ee[1] / KEYPOINT_SCALE_M,
                ee[2] / KEYPOINT_SCALE_M,
                state.gripper,
            ],
            4,
            &self.device,
        )?;
        let features = Tensor::cat(&[relative, robot], 0)?.unsqueeze(0)?;
        mlp_2.forward(&mlp_1.forward(&features)?.gelu()?)
    }

    /// Greedy generation of up to `budget` tokens for every sequence in the batch, continuing
    /// `cache` from the logits `last` (`[batch, vocab]`). Returns the generated texts.
    fn generate(
        &self,
        cache: &mut KvCache,
        mut last: Tensor,
        budget: usize,
    ) -> Result<Vec<String>> {
        let batch = last.dim(0)?;
        let mut ids: Vec<Vec<u32>> = vec![Vec::new(); batch];
        let first_action = self.actions.first_id() as u32;
        for _ in 0..budget {
            // Action ids are not text: mask them out of the reasoning.
            let next: Vec<u32> = last
                .narrow(D::Minus1, 0, first_action as usize)?
                .argmax(D::Minus1)?
                .to_vec1()?;
            for (seq, &t) in ids.iter_mut().zip(&next) {
                seq.push(t);
            }
            let emb = self
                .decoder
                .embed(&Tensor::from_vec(next, (batch, 1), &self.device)?)?;
            let out = self.decoder.forward(&emb, cache, true, Mode::Inference)?;
            last = out.logits.expect("asked for logits").squeeze(1)?;
        }
        ids.iter()
            .map(|seq| self.text.decode(seq).map_err(candle_core::Error::msg))
            .collect()
    }

    /// Runs `segments` after `cache` for a batch of `batch` sequences (one per row of
    /// `actions` where the segments hold the candidate's action, else identical); returns the
    /// generated reasoning of a `Reasoning` segment, the final output's last-position hidden
    /// state, and the hidden states of the first forward pass, which starts with
    /// the action tokens when the segments do.
    fn run_shared(
        &self,
        segments: &[Segment],
        obs: Option<&Observation>,
        cache: &mut KvCache,
        actions: Option<&Tensor>,
    ) -> Result<SharedRun> {
        let batch = actions.map(|a| a.dim(0)).transpose()?.unwrap_or(1);
        let mut pending: Vec<Tensor> = Vec::new();
        let mut reasoning = None;
        let mut last: Option<(Tensor, Tensor)> = None;
        let mut first_hidden: Option<Tensor> = None;
        let mut flush =
            |pending: &mut Vec<Tensor>, cache: &mut KvCache| -> Result<Option<(Tensor, Tensor)>> {
                if pending.is_empty() {
                    return Ok(None);
                }
                let x = Tensor::cat(pending, 1)?;
                pending.clear();
                let out = self.decoder.forward(&x, cache, true, Mode::Inference)?;
                let t = out.hidden.dim(1)?;
                let hidden = out.hidden.narrow(1, t - 1, 1)?.squeeze(1)?;
                let logits = out
                    .logits
                    .expect("asked for logits")
                    .narrow(1, t - 1, 1)?
                    .squeeze(1)?;
                first_hidden.get_or_insert(out.hidden);
                Ok(Some((hidden, logits)))
            };
        for s in segments {
            match s {
                Segment::Text(t) => pending.push(self.embed_text(t, batch)?),
                Segment::Scene => pending.push(
                    self.scene_embeds(obs.expect("the scene is in the prefix"), Mode::Inference)?,
                ),
                Segment::Action => {
                    pending.push(actions.expect("candidate segments carry actions").clone())
                }
                Segment::Reasoning => {
                    if let Some(l) = flush(&mut pending, cache)? {
                        last = Some(l);
                    }
                    let logits = last
                        .as_ref()
                        .map(|l| l.1.clone())
                        .expect("reasoning follows a prompt");
                    reasoning = Some(self.generate(cache, logits, self.cfg.reasoning_budget)?);
                }
            }
        }
        if let Some(l) = flush(&mut pending, cache)? {
            last = Some(l);
        }
        let (hidden, _) = last.expect("segments are not empty");
        Ok(SharedRun {
            reasoning,
            hidden,
            first_hidden: first_hidden.expect("segments are not empty"),
        })
    }

    /// The reward head's input: the score position's hidden state (`[k, hidden]`) and, where
    /// the configuration says so, the mean hidden state of the action tokens that open
    /// `candidate_hidden` (`[k, t, hidden]`, the candidate segment's first forward pass).
    fn head_input(&self, last: &Tensor, candidate_hidden: &Tensor) -> Result<Tensor> {
        if !self.cfg.reward_reads_action {
            return Ok(last.clone());
        }
        let action = candidate_hidden.narrow(1, 0, ACTION_DIM)?.mean(1)?;
        Tensor::cat(&[last, &action], 1)
    }

    /// Everything the candidates share, computed once.
    pub fn encode_prefix(&self, obs: &Observation) -> Result<Prefix> {
        let p = prompt::build(&obs.instruction, self.cfg.reasoning, self.cfg.layout);
        let mut cache = self.decoder.new_cache();
        let run = self.run_shared(&p.prefix, Some(obs), &mut cache, None)?;
        Ok(Prefix {
            cache,
            instruction: obs.instruction.clone(),
            reasoning: run.reasoning.and_then(|r| r.into_iter().next()),
            state: obs.state,
            surface: self.surface_points(obs).map(std::sync::Arc::new),
        })
    }

    /// Scores `candidates` as one batch continuing `prefix`.
    pub fn score(&self, prefix: &Prefix, candidates: &[Action]) -> Result<ModelScores> {
        let k = candidates.len();
        let p = prompt::build(&prefix.instruction, self.cfg.reasoning, self.cfg.layout);
        let actions = self.candidate_embeds(
            candidates,
            &prefix.state,
            prefix.surface.as_deref().map(Vec::as_slice),
        )?;
        let mut cache = prefix.cache.expand(k)?;
        let run = self.run_shared(&p.candidate, None, &mut cache, Some(&actions))?;
        let scores = self
            .head
            .forward(&self.head_input(&run.hidden, &run.first_hidden)?)?
            .to_vec1::<f32>()?;
        let reasoning = match (&prefix.reasoning, run.reasoning) {
            (Some(shared), Some(own)) => {
                Some(own.into_iter().map(|r| format!("{shared}\n{r}")).collect())
            }
            (Some(shared), None) => Some(vec![shared.clone(); k]),
            (None, own) => own,
        };
        Ok(ModelScores { scores, reasoning })
    }

    fn embed_segments(
        &self,
        segments: &[Segment],
        obs: &Observation,
        actions: Option<&Tensor>,
        batch: usize,
    ) -> Result<Tensor> {
        let mut parts = Vec::with_capacity(segments.len());
        for s in segments {
            parts.push(match s {
                Segment::Text(t) => self.embed_text(t, batch)?,
                Segment::Scene => self.scene_embeds(obs, Mode::Training)?,
                Segment::Action => actions.expect("candidate segments carry actions").clone(),
                Segment::Reasoning => candle_core::bail!(
                    "training reads reasoning annotations, it does not generate: use reasoning = prompted or off"
                ),
            });
        }
        Tensor::cat(&parts, 1)
    }

    /// The training forward: the scores of `candidates` as a `[k]` tensor that keeps its
    /// graph and, with `reasoning`, the cross-entropy of the annotations (see
    /// [`ReasoningTargets`] for where they attach), with composite kernels so gradients reach
    /// the scene encoder, the projector, the LoRA adapters and the reward head. The prefix is
    /// computed once for all `k`.
    pub fn forward_train(
        &self,
        obs: &Observation,
        candidates: &[Action],
        reasoning: Option<&ReasoningTargets>,
    ) -> Result<TrainOutput> {
        let k = candidates.len();
        if let Some(r) = reasoning {
            if let Some((i, _)) = r.per_candidate.iter().find(|(i, _)| *i >= k) {
                candle_core::bail!("a step-3 annotation for candidate {i} of {k}");
            }
        }
        let p = prompt::build(&obs.instruction, self.cfg.reasoning, self.cfg.layout);
        let mut cache = self.decoder.new_cache();
        let prefix = self.embed_segments(&p.prefix, obs, None, 1)?;
        let out = self
            .decoder
            .forward(&prefix, &mut cache, reasoning.is_some(), Mode::Training)?;
        // (summed cross-entropy, tokens) of every reasoning branch.
        let mut reasoning_terms: Vec<(Tensor, f32)> = Vec::new();
        if let Some(r) = reasoning {
            let last = last_position(out.logits.as_ref().expect("asked for logits"))?;
            reasoning_terms.push(self.branch_loss(
                &cache,
                &last,
                std::slice::from_ref(&r.shared),
            )?);
        }
        let mut cache = cache.expand(k)?;
        let surface = self.surface_points(obs);
        let actions = self.candidate_embeds(candidates, &obs.state, surface.as_deref())?;
        let cand = self.embed_segments(&p.candidate, obs, Some(&actions), k)?;
        let out = self
            .decoder
            .forward(&cand, &mut cache, reasoning.is_some(), Mode::Training)?;
        let t = out.hidden.dim(1)?;
        let last = out.hidden.narrow(1, t - 1, 1)?.squeeze(1)?;
        let scores = self.head.forward(&self.head_input(&last, &out.hidden)?)?;
        if let Some(r) = reasoning.filter(|r| !r.per_candidate.is_empty()) {
            let rows: Vec<u32> = r.per_candidate.iter().map(|(i, _)| *i as u32).collect();
            let index = Tensor::from_vec(rows.clone(), rows.len(), &self.device)?;
            let last = last_position(out.logits.as_ref().expect("asked for logits"))?
                .contiguous()?
                .index_select(&index, 0)?;
            let texts: Vec<String> = r.per_candidate.iter().map(|(_, t)| t.clone()).collect();
            reasoning_terms.push(self.branch_loss(&cache.select(&rows)?, &last, &texts)?);
        }
        let reasoning_loss = if reasoning_terms.is_empty() {
            None
        } else {
            let tokens: f32 = reasoning_terms.iter().map(|(_, n)| n).sum();
            let total = reasoning_terms
                .iter()
                .map(|(ce, n)| ce * *n as f64)
                .collect::<Result<Vec<_>>>()?;
            Some((Tensor::stack(&total, 0)?.sum_all()? / tokens.max(1.0) as f64)?)
        };
        Ok(TrainOutput {
            scores,
            reasoning_loss,
            action_hidden: out.hidden.narrow(1, 0, ACTION_DIM)?.mean(1)?,
        })
    }

    /// Teacher-forced cross-entropy of `texts`, one per sequence of `cache`, continuing it:
    /// `last` (`[batch, vocab]`, the logits at the cache's last position) predicts each text's
    /// first token. Texts are right-padded to one length; causal attention keeps the padding
    /// from reaching real tokens and the mask keeps it out of the loss. Returns the mean over
    /// the texts' tokens and their number.
    fn branch_loss(
        &self,
        cache: &KvCache,
        last: &Tensor,
        texts: &[String],
    ) -> Result<(Tensor, f32)> {
        let ids: Vec<Vec<u32>> = texts
            .iter()
            .map(|t| self.text.encode(t).map_err(candle_core::Error::msg))
            .collect::<Result<_>>()?;
        let len = ids.iter().map(Vec::len).max().unwrap_or(0);
        if len == 0 {
            candle_core::bail!("empty reasoning annotation");
        }
        let batch = texts.len();
        let (mut padded, mut mask) = (
            Vec::with_capacity(batch * len),
            Vec::with_capacity(batch * len),
        );
        for seq in &ids {
            for j in 0..len {
                padded.push(seq.get(j).copied().unwrap_or(0));
                mask.push(if j < seq.len() { 1f32 } else { 0.0 });
            }
        }
        let targets = Tensor::from_vec(padded, (batch, len), &self.device)?;
        let mut logits = vec![last.unsqueeze(1)?];
        if len > 1 {
            // Every token but the last is input; the branch's positions predict the next one.
            let inputs = self.decoder.embed(&targets.narrow(1, 0, len - 1)?)?;
            let out = self
                .decoder
                .forward(&inputs, &mut cache.clone(), true, Mode::Training)?;
            logits.push(out.logits.expect("asked for logits"));
        }
        let vocab = last.dim(1)?;
        let logits = Tensor::cat(&logits, 1)?.reshape((batch * len, vocab))?;
        let mask = Tensor::from_vec(mask, batch * len, &self.device)?;
        let tokens = ids.iter().map(Vec::len).sum::<usize>() as f32;
        let ce = reasoning_cross_entropy(&logits, &targets.reshape(batch * len)?, &mask)?;
        Ok((ce, tokens))
    }

    /// Each candidate scored with its own full sequence, the scene encoded every time: what
    /// serving without prefix sharing costs, and the reference prefix sharing must equal.
    pub fn score_unshared(&self, obs: &Observation, candidates: &[Action]) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(candidates.len());
        for c in candidates {
            let prefix = self.encode_prefix(obs)?;
            out.push(self.score(&prefix, std::slice::from_ref(c))?.scores[0]);
        }
        Ok(out)
    }
}

/// The gap (metres, capped at [`SURFACE_GAP_CAP_M`]) between `at` and the highest of
/// `points` under it (within [`SURFACE_RADIUS_M`] horizontally and lower than `below`), and
/// whether any was measured there; the cap where none was.
fn surface_gap_at(points: &[[f32; 3]], at: [f32; 3], below: f32) -> (f32, f32) {
    match surface_height_below(points, (at[0], at[1]), SURFACE_RADIUS_M, below) {
        Some(h) => ((at[2] - h).min(SURFACE_GAP_CAP_M), 1.0),
        None => (SURFACE_GAP_CAP_M, 0.0),
    }
}

/// The gap under the end effector at `ee` ([`surface_gap_at`], below [`SURFACE_CLEARANCE_M`]
/// under it, so that the gripper's own fingers do not count), which every candidate shares.
fn surface_gap_under_gripper(points: &[[f32; 3]], ee: [f32; 3]) -> (f32, f32) {
    surface_gap_at(points, ee, ee[2] - SURFACE_CLEARANCE_M)
}

/// What the surface-gap embedding reads for a candidate whose translation is `delta` from the
/// end effector at `ee`, from the depth map's measured `points`: the gap under the target point
/// ([`surface_gap_at`], below [`SURFACE_CLEARANCE_M`] under the gripper now, so that its own
/// fingers do not count) and whether a surface was measured there; `now`, the same under the
/// end effector ([`surface_gap_under_gripper`]); and the difference of the two gaps, what the
/// candidate changes. Gaps are scaled by [`SURFACE_SCALE_M`].
fn surface_features(
    points: &[[f32; 3]],
    ee: [f32; 3],
    delta: [f32; 3],
    (now, seen_now): (f32, f32),
) -> [f32; SURFACE_FEATURES] {
    let target = [0, 1, 2].map(|d| ee[d] + delta[d]);
    let (after, seen_after) =
        surface_gap_at(points, target, ee[2].min(target[2]) - SURFACE_CLEARANCE_M);
    [
        after / SURFACE_SCALE_M,
        seen_after,
        now / SURFACE_SCALE_M,
        seen_now,
        (after - now) / SURFACE_SCALE_M,
    ]
}

/// The logits at the last position, `[batch, seq, vocab]` to `[batch, vocab]`.
fn last_position(logits: &Tensor) -> Result<Tensor> {
    let t = logits.dim(1)?;
    logits.narrow(1, t - 1, 1)?.squeeze(1)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;
    use verispace_common::{Camera, Depth, Intrinsics, RobotState};

    pub(crate) fn stats() -> ActionStats {
        ActionStats {
            q01: [-0.03, -0.03, -0.03, -0.2, -0.2, -0.2, 0.0],
            q99: [0.03, 0.03, 0.03, 0.2, 0.2, 0.2, 1.0],
            mask: [true, true, true, true, true, true, false],
        }
    }

    pub(crate) fn observation(w: u32, h: u32) -> Observation {
        let n = (w * h) as usize;
        Observation {
            v: 1,
            robot: "arm".into(),
            step: 3,
            stamp_ns: 0,
            instruction: "put carrot on plate".into(),
            camera: Camera {
                width: w,
                height: h,
                rgb: (0..n * 3).map(|i| (i * 13 % 256) as u8).collect(),
                depth: Depth::from_metres(
                    &(0..n)
                        .map(|i| {
                            if i % 17 == 0 {
                                0.0
                            } else {
                                0.6 + 0.001 * (i % 50) as f32
                            }
                        })
                        .collect::<Vec<_>>(),
                ),
                intrinsics: Intrinsics {
                    fx: w as f32,
                    fy: w as f32,
                    cx: w as f32 / 2.0,
                    cy: h as f32 / 2.0,
                },
                extrinsics: [
                    1.0, 0.0, 0.0, 0.3, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.8, 0.0, 0.0, 0.0,
                    1.0,
                ],
            },
            wrist_camera: None,
            state: RobotState {
                ee_position: [0.3, 0.0, 0.2],
                ee_orientation: [0.0, 0.0, 0.0, 1.0],
                gripper: 1.0,
            },
        }
    }

    pub(crate) fn small(reasoning: Reasoning, layout: Layout) -> (VeriSpace, VarMap) {
        small_with(|cfg| {
            cfg.reasoning = reasoning;
            cfg.layout = layout;
        })
    }

    /// The small test model (prompted reasoning, shared-reasoning layout) with `change` made
    /// to its configuration.
    fn small_with(change: impl FnOnce(&mut ModelConfig)) -> (VeriSpace, VarMap) {
        let text = super::super::text::build_tiny_tokenizer(300).unwrap();
        let mut cfg = ModelConfig::tiny(text.vocab_size());
        cfg.vision.image_size = 64;
        cfg.scene.seeds = 8;
        cfg.reasoning = Reasoning::Prompted;
        cfg.layout = Layout::SharedReasoning;
        cfg.reasoning_budget = 4;
        change(&mut cfg);
        let vm = VarMap::new();
        let model = VeriSpace::new(
            cfg,
            text,
            stats(),
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        (model, vm)
    }

    fn candidates(k: usize) -> Vec<Action> {
        (0..k)
            .map(|i| {
                Action([
                    0.004 * i as f32 - 0.01,
                    0.002,
                    -0.003 * i as f32,
                    0.0,
                    0.01 * i as f32,
                    0.0,
                    (i % 2) as f32,
                ])
            })
            .collect()
    }

    #[test]
    fn shared_prefix_scores_equal_unshared_in_every_mode() {
        let obs = observation(80, 60);
        for (reasoning, layout) in [
            (Reasoning::Off, Layout::Paper),
            (Reasoning::Prompted, Layout::Paper),
            (Reasoning::Prompted, Layout::SharedReasoning),
            (Reasoning::Generate, Layout::SharedReasoning),
            (Reasoning::Generate, Layout::Paper),
        ] {
            let (model, _vm) = small(reasoning, layout);
            let cands = candidates(5);
            let prefix = model.encode_prefix(&obs).unwrap();
            let shared = model.score(&prefix, &cands).unwrap();
            let alone = model.score_unshared(&obs, &cands).unwrap();
            let diff = shared
                .scores
                .iter()
                .zip(&alone)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(diff <= 1e-4, "{reasoning:?}/{layout:?}: {diff}");
            assert_eq!(shared.reasoning.is_some(), reasoning == Reasoning::Generate);
            if let Some(r) = &shared.reasoning {
                assert_eq!(r.len(), 5);
            }
        }
    }

    #[test]
    fn gradients_reach_every_trainable_part_and_a_step_lowers_the_loss() {
        use candle_nn::Optimizer;
        let (model, vm) = small(Reasoning::Prompted, Layout::SharedReasoning);
        let obs = observation(64, 64);
        let c = candidates(4);
        let pairs = [(0u32, 1u32), (0, 2), (3, 1), (3, 2), (0, 3)];
        let loss = || {
            let out = model.forward_train(&obs, &c, None).unwrap();
            super::super::objective::bradley_terry(&out.scores, &pairs).unwrap()
        };
        // The training forward scores what inference scores.
        let train = model
            .forward_train(&obs, &c, None)
            .unwrap()
            .scores
            .to_vec1::<f32>()
            .unwrap();
        let infer = model
            .score(&model.encode_prefix(&obs).unwrap(), &c)
            .unwrap()
            .scores;
        for (a, b) in train.iter().zip(&infer) {
            assert!((a - b).abs() <= 1e-4, "{a} vs {b}");
        }
        let trainable: Vec<candle_core::Var> = {
            let data = vm.data().lock().unwrap();
            let mut names: Vec<&String> = data
                .keys()
                .filter(|n| TRAINED.iter().any(|p| n.starts_with(p)))
                .collect();
            names.sort();
            assert!(
                names.iter().any(|n| n.contains("lora_a"))
                    && names
                        .iter()
                        .any(|n| n.starts_with("scene.aggregation.kernel"))
                    && names.iter().any(|n| n.starts_with("action_values.fc1"))
            );
            names.iter().map(|n| data[*n].clone()).collect()
        };
        // One plain gradient-descent step, not the trainer's AdamW: Adam's first step moves
        // every parameter by about the learning rate whatever its gradient, which from an
        // unlucky random initialisation (about one in two hundred) raises the loss. A small
        // enough step along the negative gradient lowers it whenever the gradient is right;
        // over 150 random initialisations this one lowered it by 2e-5 at the least.
        let l0 = loss();
        let mut sgd = candle_nn::SGD::new(trainable.clone(), 1e-2).unwrap();
        sgd.backward_step(&l0).unwrap();
        let l1 = loss();
        // LoRA's B starts at zero, so A's first gradient is zero by construction: after the
        // step every trainable part must have one.
        let grads = l1.backward().unwrap();
        let data = vm.data().lock().unwrap();
        for (name, var) in data.iter().filter(|(_, v)| {
            trainable
                .iter()
                .any(|t| t.as_tensor().id() == v.as_tensor().id())
        }) {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let n: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(n > 0.0 && n.is_finite(), "{name}: {n}");
        }
        let (a, b): (f32, f32) = (l0.to_scalar().unwrap(), l1.to_scalar().unwrap());
        assert!(b < a, "one step lowers the loss: {a} -> {b}");
    }

    #[test]
    fn reasoning_branches_leave_the_scores_alone_and_ignore_padding() {
        let (model, vm) = small(Reasoning::Prompted, Layout::SharedReasoning);
        let obs = observation(64, 64);
        let c = candidates(2);
        let (short, long) = (
            "The action keeps it open.".to_string(),
            "The action moves the gripper 3 cm forward and 2 cm left, and closes it.".to_string(),
        );
        let targets = |effects: Vec<String>| {
            ReasoningTargets::new(
                "The plate is visible.",
                "Now the carrot is left of the plate.",
                effects.into_iter().enumerate(),
            )
        };
        let tokens = |t: &str| model.text.encode(t).unwrap().len() as f32;
        // The token-weighted loss sum of one forward, and its token count.
        let total = |cands: &[Action], r: &ReasoningTargets| -> f32 {
            let out = model.forward_train(&obs, cands, Some(r)).unwrap();
            let n = tokens(&r.shared) + r.per_candidate.iter().map(|(_, e)| tokens(e)).sum::<f32>();
            out.reasoning_loss.unwrap().to_scalar::<f32>().unwrap() * n
        };
        let both = targets(vec![short.clone(), long.clone()]);
        let with = model.forward_train(&obs, &c, Some(&both)).unwrap();
        let without = model.forward_train(&obs, &c, None).unwrap();
        assert!(without.reasoning_loss.is_none());
        let (a, b): (Vec<f32>, Vec<f32>) = (
            with.scores.to_vec1().unwrap(),
            without.scores.to_vec1().unwrap(),
        );
        assert!(
            a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-5),
            "{a:?} vs {b:?}"
        );

        // With S the shared text's loss and c_i each candidate's: the batch gives S + c_0 + c_1,
        // each alone S + c_i, and candidate 0 twice S + 2 c_0. If the short text's padding
        // leaked into the batch, the first would not equal the combination of the others.
        let batch = total(&c, &both);
        let first_alone = total(&c[..1], &targets(vec![short.clone()]));
        let second_alone = total(&c[1..], &targets(vec![long.clone()]));
        let first_twice = total(&[c[0], c[0]], &targets(vec![short.clone(), short.clone()]));
        let expected = first_twice - first_alone + second_alone;
        assert!(
            (batch - expected).abs() <= 1e-3 * batch.abs(),
            "{batch} vs {expected}"
        );
        // Training step 3 of the second candidate only is that candidate's term alone.
        let only_second = ReasoningTargets {
            per_candidate: vec![both.per_candidate[1].clone()],
            ..both.clone()
        };
        let subset = total(&c, &only_second);
        assert!(
            (subset - second_alone).abs() <= 1e-3 * subset.abs(),
            "{subset} vs {second_alone}"
        );

        // The reasoning loss trains the adapters and the scene encoder too.
        let grads = with.reasoning_loss.unwrap().backward().unwrap();
        let data = vm.data().lock().unwrap();
        for prefix in ["adapters.", "scene.", "multi_modal_projector."] {
            assert!(
                data.iter()
                    .filter(|(n, _)| n.starts_with(prefix))
                    .any(|(_, v)| grads.get(v.as_tensor()).is_some_and(|g| g
                        .abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                        > 0.0)),
                "{prefix}"
            );
        }
    }

    #[test]
    fn every_ablation_builds_saves_loads_and_scores() {
        let obs = observation(64, 64);
        let text = super::super::text::build_tiny_tokenizer(300).unwrap();
        let variants: Vec<(&str, Box<dyn Fn(&mut ModelConfig)>)> = vec![
            ("no-depth", Box::new(|c| c.use_depth = false)),
            ("no-d3se", Box::new(|c| c.scene.d3se = false)),
            ("action-point", Box::new(|c| c.action_point = true)),
            ("sub-points", Box::new(|c| c.scene.sub_points = 4)),
            ("gripper-state", Box::new(|c| c.gripper_state = true)),
            ("surface-gap", Box::new(|c| c.surface_gap = true)),
            ("keypoints", Box::new(|c| c.keypoints = 4)),
            (
                "keypoints-no-depth",
                Box::new(|c| {
                    c.keypoints = 4;
                    c.use_depth = false;
                }),
            ),
            ("fps", Box::new(|c| c.scene.aggregation = Aggregation::Fps)),
            (
                "voxel",
                Box::new(|c| c.scene.aggregation = Aggregation::Voxel),
            ),
            ("reasoning-off", Box::new(|c| c.reasoning = Reasoning::Off)),
            (
                "head-reads-action",
                Box::new(|c| c.reward_reads_action = true),
            ),
            (
                "reasoning-generate",
                Box::new(|c| c.reasoning = Reasoning::Generate),
            ),
        ];
        for (name, change) in variants {
            let mut cfg = ModelConfig::tiny(text.vocab_size());
            cfg.vision.image_size = 64;
            cfg.scene.seeds = 8;
            cfg.reasoning_budget = 3;
            change(&mut cfg);
            let (model, vm) =
                super::super::checkpoint::init(cfg, text.clone(), stats(), 0, &Device::Cpu)
                    .unwrap();
            let dir = std::env::temp_dir()
                .join(format!("verispace-ablation-{name}-{}", std::process::id()));
            super::super::checkpoint::save(&dir, &model, &stats(), &text, &vm).unwrap();
            let loaded = super::super::checkpoint::load(&dir, &Device::Cpu).unwrap();
            let s = loaded
                .score(&loaded.encode_prefix(&obs).unwrap(), &candidates(3))
                .unwrap();
            assert!(s.scores.iter().all(|v| v.is_finite()), "{name}");
        }
    }

    /// The largest change in three candidates' scores when the observation's robot state
    /// is changed by `change`.
    fn score_shift(model: &VeriSpace, change: impl Fn(&mut RobotState)) -> f32 {
        let c = candidates(3);
        let mut obs = observation(64, 64);
        let before = model
            .score(&model.encode_prefix(&obs).unwrap(), &c)
            .unwrap();
        change(&mut obs.state);
        let after = model
            .score(&model.encode_prefix(&obs).unwrap(), &c)
            .unwrap();
        before
            .scores
            .iter()
            .zip(&after.scores)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }

    /// The gradients of the summed squared scores of a training forward on the test
    /// observation's candidates.
    fn score_gradients(model: &VeriSpace) -> candle_core::backprop::GradStore {
        model
            .forward_train(&observation(64, 64), &candidates(3), None)
            .unwrap()
            .scores
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    /// Whether any of `vm`'s weights under `prefix` has a gradient in `grads`.
    fn reached(vm: &VarMap, grads: &candle_core::backprop::GradStore, prefix: &str) -> bool {
        vm.data()
            .lock()
            .unwrap()
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .any(|(_, v)| grads.get(v.as_tensor()).is_some())
    }

    #[test]
    fn the_action_point_starts_from_the_observed_end_effector() {
        let moved = |model: &VeriSpace| score_shift(model, |s| s.ee_position[0] += 0.05);
        let (plain, _vm) = small(Reasoning::Prompted, Layout::SharedReasoning);
        // Without the action point nothing reads the robot state.
        assert!(!plain.config().action_point);
        assert_eq!(moved(&plain), 0.0);
        let (model, _vm) = small_with(|c| c.action_point = true);
        assert!(moved(&model) > 1e-6, "the scores read where the gripper is");
        // It is embedded by D3SE's position encoding, so it needs depth and D3SE.
        let mut cfg = model.config().clone();
        cfg.scene.d3se = false;
        assert!(cfg.check().unwrap_err().contains("action_point"));
    }

    #[test]
    fn the_gripper_state_reaches_the_scores_only_when_configured() {
        // The test observation's gripper is open (1.0); 0.3 is closed on an object.
        let change = |model: &VeriSpace| score_shift(model, |s| s.gripper = 0.3);
        let (plain, _vm) = small(Reasoning::Prompted, Layout::SharedReasoning);
        assert!(!plain.config().gripper_state);
        assert_eq!(change(&plain), 0.0);
        let (model, vm) = small_with(|c| c.gripper_state = true);
        assert!(change(&model) > 1e-6, "the scores read the gripper opening");
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert!(names
            .iter()
            .any(|n| n.starts_with("robot_state.") && TRAINED.iter().any(|p| n.starts_with(p))));
    }

    #[test]
    fn surface_features_measure_the_gap_under_the_target_and_under_the_gripper() {
        // A table at z = 0 on a 1 cm grid, with a 2 cm-wide object whose top is at 2.5 cm.
        let mut points = Vec::new();
        for i in -10i32..=10 {
            for j in -10i32..=10 {
                let (x, y) = (i as f32 * 0.01, j as f32 * 0.01);
                let on_object = i.abs() <= 1 && j.abs() <= 1;
                points.push([x, y, if on_object { 0.025 } else { 0.0 }]);
            }
        }
        let features = |ee: [f32; 3], delta: [f32; 3]| {
            surface_features(&points, ee, delta, surface_gap_under_gripper(&points, ee))
        };
        // The gripper 8 cm up, above the object; the candidate lowers it by 4 cm.
        let f = features([0.0, 0.0, 0.08], [0.0, 0.0, -0.04]);
        let expected = [0.015 / 0.05, 1.0, 0.055 / 0.05, 1.0, -0.04 / 0.05];
        for (got, want) in f.iter().zip(expected) {
            assert!((got - want).abs() < 1e-5, "{f:?}");
        }
        // Lowered past the object's top, the target's surface is the table's beside it.
        let f = features([0.0, 0.0, 0.08], [0.0, 0.0, -0.06]);
        assert!((f[0] - 0.02 / 0.05).abs() < 1e-5, "{f:?}");
        // Beyond the measured points nothing is seen, and the gap is the cap.
        let f = features([0.5, 0.0, 0.08], [0.0, 0.0, 0.0]);
        assert_eq!(
            f[..4],
            [SURFACE_GAP_CAP_M / 0.05, 0.0, SURFACE_GAP_CAP_M / 0.05, 0.0]
        );
    }

    #[test]
    fn the_surface_gap_reaches_the_scores_only_when_configured_and_trains() {
        let raised = |model: &VeriSpace| score_shift(model, |s| s.ee_position[2] += 0.02);
        let (plain, _vm) = small(Reasoning::Prompted, Layout::SharedReasoning);
        assert_eq!(raised(&plain), 0.0);
        let (model, vm) = small_with(|c| c.surface_gap = true);
        assert!(
            raised(&model) > 1e-6,
            "the scores read the gap under the gripper"
        );
        let grads = score_gradients(&model);
        assert!(
            reached(&vm, &grads, "surface_gap.mlp_1") && reached(&vm, &grads, "surface_gap.mlp_2")
        );
        let data = vm.data().lock().unwrap();
        assert!(data
            .keys()
            .filter(|n| n.starts_with("surface_gap."))
            .all(|n| TRAINED.iter().any(|p| n.starts_with(p))));
        // It reads the depth map, so the RGB-only model cannot have it.
        let mut cfg = model.config().clone();
        cfg.use_depth = false;
        assert!(cfg.check().unwrap_err().contains("surface_gap"));
    }

    #[test]
    fn the_keypoint_tokens_locate_in_3d_only_with_depth_and_train_only_that_embedding() {
        let moved = |model: &VeriSpace| score_shift(model, |s| s.ee_position[1] -= 0.04);
        // RGB only: the image token alone, which knows nothing of the robot state.
        let (flat, vm) = small_with(|c| {
            c.keypoints = 4;
            c.use_depth = false;
        });
        assert_eq!(moved(&flat), 0.0);
        assert!(!vm
            .data()
            .lock()
            .unwrap()
            .keys()
            .any(|n| n.starts_with("keypoints_3d.")));
        // With depth the 3D token places the keypoints relative to the end effector.
        let (model, vm) = small_with(|c| c.keypoints = 4);
        assert!(
            moved(&model) > 1e-6,
            "the 3D keypoints read where the gripper is"
        );
        let grads = score_gradients(&model);
        assert!(
            reached(&vm, &grads, "keypoints_3d.mlp_1")
                && reached(&vm, &grads, "keypoints_3d.mlp_2")
        );
        // The keypoint layer is the policy's and stays frozen: no trained prefix names it.
        for name in vm
            .data()
            .lock()
            .unwrap()
            .keys()
            .filter(|n| n.starts_with("keypoints."))
        {
            assert!(!TRAINED.iter().any(|p| name.starts_with(p)), "{name}");
        }
    }

    #[test]
    fn permuting_the_candidates_permutes_the_scores() {
        let (model, _vm) = small(Reasoning::Prompted, Layout::SharedReasoning);
        let obs = observation(64, 64);
        let prefix = model.encode_prefix(&obs).unwrap();
        let c = candidates(6);
        let a = model.score(&prefix, &c).unwrap().scores;
        let order = [3usize, 0, 5, 1, 4, 2];
        let permuted: Vec<Action> = order.iter().map(|&i| c[i]).collect();
        let b = model.score(&prefix, &permuted).unwrap().scores;
        for (j, &i) in order.iter().enumerate() {
            assert!((b[j] - a[i]).abs() <= 1e-5, "{j}");
        }
        assert!(a.iter().all(|s| s.is_finite()));
    }
}
