//! The CLIP vision encoder as LLaVA and OpenVLA-style policies use it, and LLaVA's multimodal
//! projector.
//!
//! LLaVA feeds the language model the patch tokens of the *penultimate* encoder layer (Hugging
//! Face's `hidden_states[-2]`, `vision_feature_layer = -2`), without the class token, so the
//! encoder runs its first `L - 1` layers and never loads the last one. The tower is written here
//! rather than taken from candle-transformers because the base policy trains it: candle's CLIP
//! uses fused layer norms and softmax, which carry no gradient. [`Mode::Training`] uses
//! composite operations only; [`Mode::Inference`] the fused kernels. Weight names are Hugging
//! Face's `CLIPVisionModel` ones (`embeddings.patch_embedding`, `embeddings.class_embedding`,
//! `embeddings.position_embedding`, `pre_layrnorm`, `encoder.layers.{i}.{self_attn.{q,k,v,out}_proj,
//! layer_norm1, mlp.fc1, mlp.fc2, layer_norm2}`), so real CLIP checkpoints load unchanged.

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::{linear, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::decoder::Mode;

/// CLIP's pixel normalisation.
const MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_1];
/// CLIP's layer-norm epsilon.
const LN_EPS: f32 = 1e-5;

/// The vision tower's shape, in the names of a Hugging Face `CLIPVisionConfig`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
}

impl VisionConfig {
    /// CLIP ViT-L/14 at 336 pixels, LLaVA-1.5's tower.
    pub fn vit_large_patch14_336() -> Self {
        VisionConfig {
            image_size: 336,
            patch_size: 14,
            hidden_size: 1024,
            intermediate_size: 4096,
            num_hidden_layers: 24,
            num_attention_heads: 16,
        }
    }

    /// Patches per side.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }
}

struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    fn new(size: usize, vb: VarBuilder) -> Result<Self> {
        Ok(LayerNorm {
            weight: vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))?,
        })
    }

    fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match mode {
            Mode::Inference => {
                candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, LN_EPS)
            }
            Mode::Training => candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, LN_EPS),
        }
    }
}

struct EncoderLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl EncoderLayer {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let attn = vb.pp("self_attn");
        Ok(EncoderLayer {
            q: linear(h, h, attn.pp("q_proj"))?,
            k: linear(h, h, attn.pp("k_proj"))?,
            v: linear(h, h, attn.pp("v_proj"))?,
            out: linear(h, h, attn.pp("out_proj"))?,
            norm1: LayerNorm::new(h, vb.pp("layer_norm1"))?,
            norm2: LayerNorm::new(h, vb.pp("layer_norm2"))?,
            fc1: linear(h, cfg.intermediate_size, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(cfg.intermediate_size, h, vb.pp("mlp").pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor, heads: usize, mode: Mode) -> Result<Tensor> {
        let (b, t, h) = x.dims3()?;
        let hd = h / heads;
        let normed = self.norm1.forward(x, mode)?;
        let split = |y: Tensor| y.reshape((b, t, heads, hd))?.transpose(1, 2)?.contiguous();
        let q = split((self.q.forward(&normed)? * (hd as f64).powf(-0.5))?)?;
        let k = split(self.k.forward(&normed)?)?;
        let v = split(self.v.forward(&normed)?)?;
        let scores = q.matmul(&k.t()?.contiguous()?)?;
        let probs = match mode {
            Mode::Inference => candle_nn::ops::softmax_last_dim(&scores)?,
            Mode::Training => candle_nn::ops::softmax(&scores, D::Minus1)?,
        };
        let attn = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, t, h))?;
        let x = (x + self.out.forward(&attn)?)?;
        let normed = self.norm2.forward(&x, mode)?;
        let hidden = self.fc1.forward(&normed)?;
        // quick_gelu(x) = x * sigmoid(1.702 x), written out so that it has a backward pass.
        let gate = ((hidden.affine(-1.702, 0.0)?.exp()? + 1.0)?).recip()?;
        x + self.fc2.forward(&(hidden * gate)?)?
    }
}

/// Fixed 2-D sine-cosine position embeddings for a `grid x grid` tower of width `hidden`, with
/// a zero row for the class token first: `[grid^2 + 1, hidden]`. A tower trained from scratch
/// starts from these instead of random ones (as MAE does), so that it knows where each patch
/// is from the first step; the embeddings stay trainable.
pub fn sincos_position_embeddings(grid: usize, hidden: usize, dev: &Device) -> Result<Tensor> {
    let quarter = hidden / 4;
    let mut rows = vec![0f32; (grid * grid + 1) * hidden];
    for y in 0..grid {
        for x in 0..grid {
            let row = &mut rows[(1 + y * grid + x) * hidden..][..hidden];
            for (axis, pos) in [(0, y as f32), (1, x as f32)] {
                for i in 0..quarter {
                    let freq = 1.0 / 10000f32.powf(i as f32 / quarter.max(1) as f32);
                    row[axis * 2 * quarter + i] = (pos * freq).sin();
                    row[axis * 2 * quarter + quarter + i] = (pos * freq).cos();
                }
            }
        }
    }
    Tensor::from_vec(rows, (grid * grid + 1, hidden), dev)
}

/// The vision tower (weights under `vision_model.` in a CLIP checkpoint).
pub struct VisionEncoder {
    cfg: VisionConfig,
    /// `embeddings.patch_embedding.weight`, `[hidden, 3, p, p]`, flattened to
    /// `[hidden, 3 p p]` so that patch embedding is one matmul.
    patch: Tensor,
    class: Tensor,
    positions: Tensor,
    pre_norm: LayerNorm,
    layers: Vec<EncoderLayer>,
}

impl VisionEncoder {
    /// `vb` points at the tower (`vision_tower.vision_model` in llava-hf checkpoints).
    pub fn new(cfg: VisionConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.num_hidden_layers < 2 {
            candle_core::bail!(
                "the vision tower needs at least 2 layers to have a penultimate one"
            );
        }
        let (h, p) = (cfg.hidden_size, cfg.patch_size);
        let emb = vb.pp("embeddings");
        let patch = emb
            .pp("patch_embedding")
            .get_with_hints(
                (h, 3, p, p),
                "weight",
                candle_nn::init::DEFAULT_KAIMING_NORMAL,
            )?
            .reshape((h, 3 * p * p))?;
        let class = emb.get_with_hints(
            h,
            "class_embedding",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let positions = emb.pp("position_embedding").get_with_hints(
            (cfg.grid() * cfg.grid() + 1, h),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let pre_norm = LayerNorm::new(h, vb.pp("pre_layrnorm"))?;
        // The last layer's output is never used (LLaVA reads the penultimate one).
        let layers = (0..cfg.num_hidden_layers - 1)
            .map(|i| EncoderLayer::new(&cfg, vb.pp("encoder").pp("layers").pp(i)))
            .collect::<Result<_>>()?;
        Ok(VisionEncoder {
            cfg,
            patch,
            class,
            positions,
            pre_norm,
            layers,
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// Resizes (bilinear) a row-major RGB image to the tower's resolution and normalises it:
    /// `[1, 3, S, S]`.
    pub fn preprocess(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        dev: &Device,
    ) -> Result<Tensor> {
        let s = self.cfg.image_size;
        let mut out = vec![0f32; 3 * s * s];
        for y in 0..s {
            let fy =
                ((y as f32 + 0.5) * height as f32 / s as f32 - 0.5).clamp(0.0, (height - 1) as f32);
            let (y0, wy) = (fy.floor() as usize, fy.fract());
            let y1 = (y0 + 1).min(height - 1);
            for x in 0..s {
                let fx = ((x as f32 + 0.5) * width as f32 / s as f32 - 0.5)
                    .clamp(0.0, (width - 1) as f32);
                let (x0, wx) = (fx.floor() as usize, fx.fract());
                let x1 = (x0 + 1).min(width - 1);
                for c in 0..3 {
                    let p = |yy: usize, xx: usize| rgb[(yy * width + xx) * 3 + c] as f32 / 255.0;
                    let v = (p(y0, x0) * (1.0 - wx) + p(y0, x1) * wx) * (1.0 - wy)
                        + (p(y1, x0) * (1.0 - wx) + p(y1, x1) * wx) * wy;
                    out[c * s * s + y * s + x] = (v - MEAN[c]) / STD[c];
                }
            }
        }
        Tensor::from_vec(out, (1, 3, s, s), dev)
    }

    /// Patch tokens of the penultimate layer, class token dropped: `[batch, grid^2, hidden]`,
    /// with the fused inference kernels.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        self.forward_mode(pixels, Mode::Inference)
    }

    /// [`Self::forward`] in the given mode; [`Mode::Training`] keeps gradients.
    pub fn forward_mode(&self, pixels: &Tensor, mode: Mode) -> Result<Tensor> {
        let (b, c, _, _) = pixels.dims4()?;
        let (p, g, h) = (self.cfg.patch_size, self.cfg.grid(), self.cfg.hidden_size);
        // [b, c, g, p, g, p] -> [b, g, g, c, p, p]: each row one patch, in the conv weight's
        // (channel, y, x) order.
        let patches = pixels
            .narrow(2, 0, g * p)?
            .narrow(3, 0, g * p)?
            .reshape((b, c, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((b * g * g, c * p * p))?;
        let embedded = patches.matmul(&self.patch.t()?)?.reshape((b, g * g, h))?;
        let class = self.class.reshape((1, 1, h))?.repeat((b, 1, 1))?;
        let x =
            Tensor::cat(&[&class, &embedded], 1)?.broadcast_add(&self.positions.unsqueeze(0)?)?;
        let mut x = self.pre_norm.forward(&x, mode)?;
        for layer in &self.layers {
            x = layer.forward(&x, self.cfg.num_attention_heads, mode)?;
        }
        x.narrow(1, 1, g * g)?.contiguous()
    }
}

/// LLaVA-1.5's two-layer projector from the vision width to the decoder width
/// (`multi_modal_projector.linear_{1,2}` in llava-hf checkpoints).
pub struct Projector {
    linear_1: Linear,
    linear_2: Linear,
}

impl Projector {
    pub fn new(vision: usize, decoder: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Projector {
            linear_1: linear(vision, decoder, vb.pp("linear_1"))?,
            linear_2: linear(decoder, decoder, vb.pp("linear_2"))?,
        })
    }
}

impl Module for Projector {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.linear_2.forward(&self.linear_1.forward(x)?.gelu()?)
    }
}

/// A spatial-softmax keypoint layer (Levine et al., "End-to-end training of deep visuomotor
/// policies", 2016): each of its channels scores every patch, a softmax over the patches makes
/// that a heat map, and each map gives its expected grid coordinates and its sharpness (how
/// much of it sits on one patch). All channels' measurements together, through a two-layer
/// MLP, become one decoder token, the way pi0 feeds the robot's state. A decoder that must act
/// on where things are then reads each object's coordinates from fixed weights of one token,
/// instead of learning to search the patches for them.
pub struct Keypoints {
    scores: Linear,
    mlp_1: Linear,
    mlp_2: Linear,
    /// `[patches, 2]`: each patch's column and row, scaled to -1..1.
    coords: Tensor,
}

/// What [`Keypoints::forward`] returns.
pub struct KeypointOutput {
    /// Each channel's score of each patch, `[batch, channels, patches]`, before the softmax.
    pub logits: Tensor,
    /// Each channel's expected column and row (-1..1) and sharpness (1 for a map on one
    /// patch, `1 / patches` for a flat one), `[batch, channels, 3]`.
    pub measurements: Tensor,
    /// The decoder token, `[batch, 1, decoder hidden]`.
    pub token: Tensor,
}

impl Keypoints {
    pub fn new(
        vision: &VisionConfig,
        channels: usize,
        decoder: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let grid = vision.grid();
        let scale = |i: usize| 2.0 * i as f32 / (grid.max(2) - 1) as f32 - 1.0;
        let coords: Vec<f32> = (0..grid * grid)
            .flat_map(|p| [scale(p % grid), scale(p / grid)])
            .collect();
        Ok(Keypoints {
            scores: linear(vision.hidden_size, channels, vb.pp("scores"))?,
            mlp_1: linear(3 * channels, decoder, vb.pp("mlp_1"))?,
            mlp_2: linear(decoder, decoder, vb.pp("mlp_2"))?,
            coords: Tensor::from_vec(coords, (grid * grid, 2), vb.device())?,
        })
    }

    /// The keypoints of `patches`, `[batch, patches, vision hidden]`. Composite operations
    /// only (the tensors are small), so it trains in either mode.
    pub fn forward(&self, patches: &Tensor) -> Result<KeypointOutput> {
        let logits = self
            .scores
            .forward(patches)?
            .transpose(1, 2)?
            .contiguous()?;
        let probs = candle_nn::ops::softmax(&logits, D::Minus1)?;
        let xy = probs.broadcast_matmul(&self.coords)?;
        let sharpness = probs.sqr()?.sum_keepdim(D::Minus1)?;
        let measurements = Tensor::cat(&[&xy, &sharpness], D::Minus1)?;
        let token = self
            .mlp_2
            .forward(&self.mlp_1.forward(&measurements.flatten_from(1)?)?.gelu()?)?
            .unsqueeze(1)?;
        Ok(KeypointOutput {
            logits,
            measurements,
            token,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, IndexOp};
    use candle_nn::VarMap;
    use candle_transformers::models::clip::text_model::Activation;
    use candle_transformers::models::clip::vision_model::{
        ClipVisionConfig, ClipVisionTransformer,
    };

    const DTYPE: DType = DType::F32;

    fn cfg(layers: usize) -> VisionConfig {
        VisionConfig {
            image_size: 32,
            patch_size: 8,
            hidden_size: 16,
            intermediate_size: 32,
            num_hidden_layers: layers,
            num_attention_heads: 2,
        }
    }

    /// candle-transformers' CLIP tower of the same shape, the reference implementation.
    fn reference(cfg: &VisionConfig, vb: VarBuilder) -> ClipVisionTransformer {
        let c = ClipVisionConfig {
            embed_dim: cfg.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: cfg.intermediate_size,
            num_hidden_layers: cfg.num_hidden_layers,
            num_attention_heads: cfg.num_attention_heads,
            projection_dim: cfg.hidden_size,
            num_channels: 3,
            image_size: cfg.image_size,
            patch_size: cfg.patch_size,
        };
        ClipVisionTransformer::new(vb, &c).unwrap()
    }

    #[test]
    fn features_match_candle_clip_at_the_penultimate_layer_in_both_modes() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let ours = VisionEncoder::new(cfg(3), VarBuilder::from_varmap(&vm, DTYPE, &dev)).unwrap();
        // candle's three-layer tower on the same weights (it adds the third layer and the
        // post-layernorm to the VarMap).
        let theirs = reference(&cfg(3), VarBuilder::from_varmap(&vm, DTYPE, &dev));
        let rgb: Vec<u8> = (0..40 * 30 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let px = ours.preprocess(&rgb, 40, 30, &dev).unwrap();
        let states = theirs.output_hidden_states(&px).unwrap();
        let penultimate = states[1].i((.., 1.., ..)).unwrap();
        let last = states[2].i((.., 1.., ..)).unwrap();
        for mode in [Mode::Inference, Mode::Training] {
            let got = ours.forward_mode(&px, mode).unwrap();
            assert_eq!(got.dims(), &[1, 16, 16]);
            let diff = crate::max_abs_diff(&got, &penultimate);
            assert!(diff < 1e-4, "{mode:?}: {diff}");
            let diff = crate::max_abs_diff(&got, &last);
            assert!(diff > 1e-3, "the last layer is not what LLaVA uses");
        }
    }

    #[test]
    fn training_mode_reaches_every_tower_weight() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = VisionEncoder::new(cfg(3), VarBuilder::from_varmap(&vm, DTYPE, &dev)).unwrap();
        let rgb: Vec<u8> = (0..32 * 32 * 3).map(|i| (i * 91 % 256) as u8).collect();
        let px = enc.preprocess(&rgb, 32, 32, &dev).unwrap();
        let loss = enc
            .forward_mode(&px, Mode::Training)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        assert!(!data.is_empty());
        for (name, var) in data.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(norm > 0.0, "{name}: zero gradient");
        }
    }

    #[test]
    fn a_keypoint_channel_measures_where_its_map_peaks() {
        let dev = Device::Cpu;
        let mut vm = VarMap::new();
        let kp = Keypoints::new(&cfg(2), 2, 8, VarBuilder::from_varmap(&vm, DTYPE, &dev)).unwrap();
        // Channel 0 scores feature 0 strongly, channel 1 nothing.
        let mut scores = vec![0f32; 2 * 16];
        scores[0] = 10.0;
        vm.set_one(
            "scores.weight",
            Tensor::from_vec(scores, (2, 16), &dev).unwrap(),
        )
        .unwrap();
        vm.set_one("scores.bias", Tensor::zeros(2, DTYPE, &dev).unwrap())
            .unwrap();
        // A 4 x 4 grid whose patch 6 (row 1, column 2) alone has feature 0.
        let mut patches = vec![0f32; 16 * 16];
        patches[6 * 16] = 5.0;
        let out = kp
            .forward(&Tensor::from_vec(patches, (1, 16, 16), &dev).unwrap())
            .unwrap();
        assert_eq!(out.logits.dims(), &[1, 2, 16]);
        assert_eq!(out.token.dims(), &[1, 1, 8]);
        let m = out
            .measurements
            .squeeze(0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let near =
            |got: &[f32], want: [f32; 3]| got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-3);
        assert!(near(&m[0], [1.0 / 3.0, -1.0 / 3.0, 1.0]), "{:?}", m[0]);
        // A flat map: the grid's centre, spread over all 16 patches.
        assert!(near(&m[1], [0.0, 0.0, 1.0 / 16.0]), "{:?}", m[1]);
    }

    #[test]
    fn preprocessing_normalises_a_flat_image() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = VisionEncoder::new(cfg(2), VarBuilder::from_varmap(&vm, DTYPE, &dev)).unwrap();
        let rgb = vec![255u8; 10 * 7 * 3];
        let t = enc
            .preprocess(&rgb, 10, 7, &dev)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(t.len(), 3 * 32 * 32);
        assert!((t[0] - (1.0 - MEAN[0]) / STD[0]).abs() < 1e-5);
        assert!((t[2 * 32 * 32] - (1.0 - MEAN[2]) / STD[2]).abs() < 1e-5);
    }
}
