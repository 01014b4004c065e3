//! LoRA: a frozen linear layer plus a trainable low-rank update,
//! `y = x W^T + b + (alpha / r) (x A^T) B^T`, with `A` (`r x in`) Kaiming-uniform and `B`
//! (`out x r`) zero, so an adapter starts as the identity change. The base weights come from
//! one `VarBuilder` (a checkpoint, frozen), the adapter from another (a `VarMap`, trained).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// Rank and scale of the adapters; `None` in a config means no adapter.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoraConfig {
    pub rank: usize,
    pub alpha: f32,
}

/// A linear layer with an optional LoRA adapter.
#[derive(Clone, Debug)]
pub struct LoraLinear {
    base: Linear,
    adapter: Option<(Tensor, Tensor, f64)>,
}

impl LoraLinear {
    /// Loads `base` weights (`weight`, and `bias` when `bias`) from `base_vb`, and creates or
    /// loads the adapter (`lora_a`, `lora_b`) from `adapter_vb` when `lora` is set.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        base_vb: VarBuilder,
        lora: Option<(LoraConfig, VarBuilder)>,
    ) -> Result<Self> {
        let base = if bias {
            candle_nn::linear(in_dim, out_dim, base_vb)?
        } else {
            candle_nn::linear_no_bias(in_dim, out_dim, base_vb)?
        };
        let adapter = match lora {
            Some((cfg, vb)) => {
                let bound = (1.0 / in_dim as f64).sqrt() * 3f64.sqrt();
                let a = vb.get_with_hints(
                    (cfg.rank, in_dim),
                    "lora_a",
                    Init::Uniform {
                        lo: -bound,
                        up: bound,
                    },
                )?;
                let b = vb.get_with_hints((out_dim, cfg.rank), "lora_b", Init::Const(0.0))?;
                Some((a, b, (cfg.alpha / cfg.rank as f32) as f64))
            }
            None => None,
        };
        Ok(LoraLinear { base, adapter })
    }
}

impl Module for LoraLinear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.base.forward(x)?;
        match &self.adapter {
            None => Ok(y),
            Some((a, b, scale)) => {
                let low = x.broadcast_matmul(&a.t()?)?.broadcast_matmul(&b.t()?)?;
                y + (low * *scale)?
            }
        }
    }
}
