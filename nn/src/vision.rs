//! The CLIP vision encoder as LLaVA uses it, and LLaVA's multimodal projector.
//!
//! LLaVA feeds the language model the patch tokens of the *penultimate* encoder layer (Hugging
//! Face's `hidden_states[-2]`, `vision_feature_layer = -2`), without the class token. candle's
//! `output_hidden_states` returns the outputs of layers 1..=L followed by the pooled output,
//! so the penultimate layer is element `L - 2` of that list, not its second-to-last element
//! (which is layer L). The encoder is frozen in every configuration here, so its fused layer
//! norms, which carry no gradient, are fine.

use candle_core::{Device, IndexOp, Module, Result, Tensor};
use candle_nn::{linear, Linear, VarBuilder};
use candle_transformers::models::clip::text_model::Activation;
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};
use serde::{Deserialize, Serialize};

/// CLIP's pixel normalisation.
const MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_1];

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

    fn clip(&self) -> ClipVisionConfig {
        ClipVisionConfig {
            embed_dim: self.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: self.intermediate_size,
            num_hidden_layers: self.num_hidden_layers,
            num_attention_heads: self.num_attention_heads,
            projection_dim: self.hidden_size,
            num_channels: 3,
            image_size: self.image_size,
            patch_size: self.patch_size,
        }
    }
}

/// The vision tower (weights under `vision_model.` in a CLIP checkpoint).
pub struct VisionEncoder {
    cfg: VisionConfig,
    vit: ClipVisionTransformer,
}

impl VisionEncoder {
    /// `vb` points at the tower (`vision_tower.vision_model` in llava-hf checkpoints).
    pub fn new(cfg: VisionConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.num_hidden_layers < 2 {
            candle_core::bail!(
                "the vision tower needs at least 2 layers to have a penultimate one"
            );
        }
        // candle substitutes a random, unsaved class embedding when the checkpoint lacks one;
        // asking for it here makes a missing tensor an error and a fresh one part of the VarMap.
        vb.pp("embeddings")
            .get(cfg.hidden_size, "class_embedding")?;
        let vit = ClipVisionTransformer::new(vb, &cfg.clip())?;
        Ok(VisionEncoder { cfg, vit })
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

    /// Patch tokens of the penultimate layer, class token dropped: `[batch, grid^2, hidden]`.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let states = self.vit.output_hidden_states(pixels)?;
        let penultimate = &states[self.cfg.num_hidden_layers - 2];
        penultimate.i((.., 1.., ..))?.contiguous()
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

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

    #[test]
    fn features_come_from_the_penultimate_layer_without_the_class_token() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let three = VisionEncoder::new(cfg(3), VarBuilder::from_varmap(&vm, DTYPE, &dev)).unwrap();
        // A two-layer tower on the same weights: its last layer is the three-layer tower's
        // penultimate one.
        let two =
            ClipVisionTransformer::new(VarBuilder::from_varmap(&vm, DTYPE, &dev), &cfg(2).clip())
                .unwrap();
        let rgb: Vec<u8> = (0..40 * 30 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let px = three.preprocess(&rgb, 40, 30, &dev).unwrap();
        let got = three.forward(&px).unwrap();
        assert_eq!(got.dims(), &[1, 16, 16]);
        let states = two.output_hidden_states(&px).unwrap();
        let want = states[1].i((.., 1.., ..)).unwrap();
        let diff = crate::max_abs_diff(&got, &want);
        assert!(diff < 1e-5, "{diff}");
        let last = three.vit.output_hidden_states(&px).unwrap()[2]
            .i((.., 1.., ..))
            .unwrap();
        let diff = crate::max_abs_diff(&got, &last);
        assert!(diff > 1e-3, "the last layer is not what LLaVA uses");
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
