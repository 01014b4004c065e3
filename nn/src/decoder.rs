//! A Llama-style decoder (the language model of LLaVA and OpenVLA) written for scoring and
//! training: it takes input embeddings, returns the final hidden state and the logits at every
//! position, keeps a KV cache that can be forked (a shared prefix continued by a batch of `k`
//! candidates), and carries LoRA adapters on the attention projections and optionally the MLP.
//!
//! Weight names follow Hugging Face's `LlamaForCausalLM` (`model.embed_tokens`,
//! `model.layers.{i}.self_attn.{q,k,v,o}_proj`, `model.layers.{i}.mlp.{gate,up,down}_proj`,
//! `model.layers.{i}.{input,post_attention}_layernorm`, `model.norm`, `lm_head`); llava-hf
//! checkpoints put them under `language_model.`. Adapter weights use the same paths with
//! `lora_a` / `lora_b` leaves in their own `VarBuilder`.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{embedding, Embedding, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::lora::{LoraConfig, LoraLinear};

/// The decoder's shape, in the names of a Hugging Face Llama `config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f32,
    pub max_position_embeddings: usize,
    /// LoRA on q, k, v and o; `None` for no adapters.
    pub lora: Option<LoraConfig>,
    /// LoRA on the MLP projections too.
    pub lora_mlp: bool,
}

impl DecoderConfig {
    /// The decoder of the project's tiny models (the base policy and the tiny verifier): 128
    /// wide, two layers, four heads, no adapters.
    pub fn tiny(vocab_size: usize) -> Self {
        DecoderConfig {
            vocab_size,
            hidden_size: 128,
            intermediate_size: 256,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 4,
            rms_norm_eps: 1e-5,
            rope_theta: 10000.0,
            max_position_embeddings: 2048,
            lora: None,
            lora_mlp: false,
        }
    }

    fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

/// Keys and values of every layer for the positions seen so far, `[batch, kv_heads, seq,
/// head_dim]` each. Appending concatenates into new tensors, so a clone is an independent fork.
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
}

impl KvCache {
    pub fn new(layers: usize) -> Self {
        KvCache {
            layers: vec![None; layers],
        }
    }

    /// Positions cached so far.
    pub fn len(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.as_ref())
            .map(|(k, _)| k.dim(2).unwrap_or(0))
            .unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The cache of the sequences at `rows` of the batch, in that order.
    pub fn select(&self, rows: &[u32]) -> Result<KvCache> {
        let device = match self.layers.iter().flatten().next() {
            Some((k, _)) => k.device().clone(),
            None => return Ok(self.clone()),
        };
        let index = Tensor::from_vec(rows.to_vec(), rows.len(), &device)?;
        let layers = self
            .layers
            .iter()
            .map(|l| match l {
                Some((k, v)) => Ok(Some((
                    k.contiguous()?.index_select(&index, 0)?,
                    v.contiguous()?.index_select(&index, 0)?,
                ))),
                None => Ok(None),
            })
            .collect::<Result<_>>()?;
        Ok(KvCache { layers })
    }

    /// A batch-1 cache repeated `batch` times, so `batch` continuations share one prefix.
    pub fn expand(&self, batch: usize) -> Result<KvCache> {
        let layers = self
            .layers
            .iter()
            .map(|l| match l {
                Some((k, v)) => Ok(Some((
                    k.repeat((batch, 1, 1, 1))?,
                    v.repeat((batch, 1, 1, 1))?,
                ))),
                None => Ok(None),
            })
            .collect::<Result<_>>()?;
        Ok(KvCache { layers })
    }
}

/// Which kernels a forward pass uses. candle's fused softmax, RMS norm and rotary kernels
/// are several times faster on the CPU but have no backward pass: whatever lies upstream of
/// them would silently get no gradient. Training must use [`Mode::Training`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Fused kernels, no gradients.
    Inference,
    /// Composite operations only, so gradients reach every trainable tensor.
    Training,
}

/// What a forward pass returns.
pub struct DecoderOutput {
    /// Final-normed hidden states, `[batch, seq, hidden]`.
    pub hidden: Tensor,
    /// `[batch, seq, vocab]`, when asked for.
    pub logits: Option<Tensor>,
}

struct Rotary {
    cos: Tensor,
    sin: Tensor,
}

impl Rotary {
    fn new(cfg: &DecoderConfig, dev: &Device) -> Result<Self> {
        let hd = cfg.head_dim();
        let inv: Vec<f32> = (0..hd / 2)
            .map(|i| 1.0 / cfg.rope_theta.powf(2.0 * i as f32 / hd as f32))
            .collect();
        let inv = Tensor::from_vec(inv, (1, hd / 2), dev)?;
        let t = Tensor::arange(0u32, cfg.max_position_embeddings as u32, dev)?
            .to_dtype(DType::F32)?
            .unsqueeze(1)?;
        let freqs = t.broadcast_mul(&inv)?;
        Ok(Rotary {
            cos: freqs.cos()?,
            sin: freqs.sin()?,
        })
    }

    /// Rotates `x` (`[b, h, t, hd]`) for positions `offset..offset + t`.
    fn apply(&self, x: &Tensor, offset: usize, mode: Mode) -> Result<Tensor> {
        let t = x.dim(2)?;
        let cos = self
            .cos
            .narrow(0, offset, t)?
            .to_dtype(x.dtype())?
            .contiguous()?;
        let sin = self
            .sin
            .narrow(0, offset, t)?
            .to_dtype(x.dtype())?
            .contiguous()?;
        match mode {
            Mode::Inference => candle_nn::rotary_emb::rope(&x.contiguous()?, &cos, &sin),
            Mode::Training => candle_nn::rotary_emb::rope_slow(x, &cos, &sin),
        }
    }
}

struct Layer {
    q: LoraLinear,
    k: LoraLinear,
    v: LoraLinear,
    o: LoraLinear,
    gate: LoraLinear,
    up: LoraLinear,
    down: LoraLinear,
    input_norm: Tensor,
    post_norm: Tensor,
}

/// The decoder.
pub struct Decoder {
    cfg: DecoderConfig,
    embed: Embedding,
    layers: Vec<Layer>,
    norm: Tensor,
    lm_head: LoraLinear,
    rotary: Rotary,
}

impl Decoder {
    /// Loads base weights from `vb` (prefix as in a `LlamaForCausalLM` checkpoint) and the
    /// adapters, when configured, from `adapters`.
    pub fn new(cfg: DecoderConfig, vb: VarBuilder, adapters: Option<VarBuilder>) -> Result<Self> {
        let (h, hd) = (cfg.hidden_size, cfg.head_dim());
        let kv = cfg.num_key_value_heads * hd;
        let m = vb.pp("model");
        let embed = embedding(cfg.vocab_size, h, m.pp("embed_tokens"))?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let l = m.pp(format!("layers.{i}"));
            let a = adapters
                .as_ref()
                .map(|a| a.pp("model").pp(format!("layers.{i}")));
            let attn = |name: &str, i: usize, o: usize| {
                let lora = cfg
                    .lora
                    .zip(a.as_ref())
                    .map(|(c, a)| (c, a.pp("self_attn").pp(name)));
                LoraLinear::new(i, o, false, l.pp("self_attn").pp(name), lora)
            };
            let mlp = |name: &str, i: usize, o: usize| {
                let lora = cfg
                    .lora
                    .filter(|_| cfg.lora_mlp)
                    .zip(a.as_ref())
                    .map(|(c, a)| (c, a.pp("mlp").pp(name)));
                LoraLinear::new(i, o, false, l.pp("mlp").pp(name), lora)
            };
            layers.push(Layer {
                q: attn("q_proj", h, h)?,
                k: attn("k_proj", h, kv)?,
                v: attn("v_proj", h, kv)?,
                o: attn("o_proj", h, h)?,
                gate: mlp("gate_proj", h, cfg.intermediate_size)?,
                up: mlp("up_proj", h, cfg.intermediate_size)?,
                down: mlp("down_proj", cfg.intermediate_size, h)?,
                input_norm: l.get_with_hints(
                    h,
                    "input_layernorm.weight",
                    candle_nn::Init::Const(1.0),
                )?,
                post_norm: l.get_with_hints(
                    h,
                    "post_attention_layernorm.weight",
                    candle_nn::Init::Const(1.0),
                )?,
            });
        }
        let norm = m.get_with_hints(h, "norm.weight", candle_nn::Init::Const(1.0))?;
        let lm_head = LoraLinear::new(h, cfg.vocab_size, false, vb.pp("lm_head"), None)?;
        let rotary = Rotary::new(&cfg, vb.device())?;
        Ok(Decoder {
            cfg,
            embed,
            layers,
            norm,
            lm_head,
            rotary,
        })
    }

    pub fn config(&self) -> &DecoderConfig {
        &self.cfg
    }

    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.layers.len())
    }

    /// Token embeddings, `[batch, seq]` ids to `[batch, seq, hidden]`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.embed.forward(ids)
    }

    /// Runs `embeds` (`[batch, seq, hidden]`) after the positions in `cache`, appending their
    /// keys and values to it, with causal attention. The cache's batch must be `batch` (see
    /// [`KvCache::expand`]).
    pub fn forward(
        &self,
        embeds: &Tensor,
        cache: &mut KvCache,
        with_logits: bool,
        mode: Mode,
    ) -> Result<DecoderOutput> {
        self.forward_prefix_lm(embeds, cache, with_logits, mode, 0)
    }

    /// [`Self::forward`] with a prefix-LM mask: the first `prefix` absolute positions attend
    /// to one another in both directions (PaliGemma's and pi0's layout for the image and the
    /// prompt), every later position causally. Decoding after such a prefix uses
    /// [`Self::forward`], whose queries all lie after the prefix.
    pub fn forward_prefix_lm(
        &self,
        embeds: &Tensor,
        cache: &mut KvCache,
        with_logits: bool,
        mode: Mode,
        prefix: usize,
    ) -> Result<DecoderOutput> {
        let (b, t, _) = embeds.dims3()?;
        let offset = cache.len();
        let mask = prefix_lm_mask(t, offset, prefix, embeds.device())?;
        let eps = self.cfg.rms_norm_eps as f32;
        let norm = |x: &Tensor, w: &Tensor| match mode {
            Mode::Inference => candle_nn::ops::rms_norm(&x.contiguous()?, w, eps),
            Mode::Training => candle_nn::ops::rms_norm_slow(x, w, eps),
        };
        let mut x = embeds.clone();
        for (layer, slot) in self.layers.iter().zip(cache.layers.iter_mut()) {
            let normed = norm(&x, &layer.input_norm)?;
            let attn = self.attention(layer, &normed, slot, offset, &mask, b, t, mode)?;
            x = (x + attn)?;
            let normed = norm(&x, &layer.post_norm)?;
            let mlp = layer
                .down
                .forward(&(layer.gate.forward(&normed)?.silu()? * layer.up.forward(&normed)?)?)?;
            x = (x + mlp)?;
        }
        let hidden = norm(&x, &self.norm)?;
        let logits = if with_logits {
            Some(self.lm_head.forward(&hidden)?)
        } else {
            None
        };
        Ok(DecoderOutput { hidden, logits })
    }

    #[allow(clippy::too_many_arguments)]
    fn attention(
        &self,
        layer: &Layer,
        x: &Tensor,
        slot: &mut Option<(Tensor, Tensor)>,
        offset: usize,
        mask: &Tensor,
        b: usize,
        t: usize,
        mode: Mode,
    ) -> Result<Tensor> {
        let (nh, nkv, hd) = (
            self.cfg.num_attention_heads,
            self.cfg.num_key_value_heads,
            self.cfg.head_dim(),
        );
        let heads = |y: Tensor, n: usize| y.reshape((b, t, n, hd))?.transpose(1, 2)?.contiguous();
        let q = self
            .rotary
            .apply(&heads(layer.q.forward(x)?, nh)?, offset, mode)?;
        let k = self
            .rotary
            .apply(&heads(layer.k.forward(x)?, nkv)?, offset, mode)?;
        let v = heads(layer.v.forward(x)?, nkv)?;
        let (k, v) = match slot.take() {
            Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
            None => (k, v),
        };
        *slot = Some((k.clone(), v.clone()));
        let (k, v) = (repeat_kv(&k, nh / nkv)?, repeat_kv(&v, nh / nkv)?);
        let scores =
            (q.matmul(&k.t()?.contiguous()?)? / (hd as f64).sqrt())?.broadcast_add(mask)?;
        let probs = match mode {
            Mode::Inference => candle_nn::ops::softmax_last_dim(&scores)?,
            Mode::Training => candle_nn::ops::softmax(&scores, D::Minus1)?,
        };
        let y = probs
            .matmul(&v.contiguous()?)?
            .transpose(1, 2)?
            .reshape((b, t, nh * hd))?;
        layer.o.forward(&y)
    }
}

fn repeat_kv(x: &Tensor, n: usize) -> Result<Tensor> {
    if n == 1 {
        return Ok(x.clone());
    }
    let (b, h, t, d) = x.dims4()?;
    x.unsqueeze(2)?
        .expand((b, h, n, t, d))?
        .reshape((b, h * n, t, d))
}

/// `[t, offset + t]`: 0 where query `i` (absolute position `offset + i`) may attend, minus
/// infinity where it may not: at positions after it, unless both lie in the first `prefix`.
fn prefix_lm_mask(t: usize, offset: usize, prefix: usize, dev: &Device) -> Result<Tensor> {
    let total = offset + t;
    let m: Vec<f32> = (0..t)
        .flat_map(|i| {
            (0..total).map(move |j| {
                let both_in_prefix = offset + i < prefix && j < prefix;
                if j > offset + i && !both_in_prefix {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
        })
        .collect();
    Tensor::from_vec(m, (t, total), dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::{Optimizer, VarMap};

    fn tiny(lora: bool) -> DecoderConfig {
        DecoderConfig {
            vocab_size: 300,
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            rms_norm_eps: 1e-5,
            rope_theta: 10000.0,
            max_position_embeddings: 128,
            lora: lora.then_some(LoraConfig {
                rank: 4,
                alpha: 8.0,
            }),
            lora_mlp: true,
        }
    }

    fn build(lora: bool) -> (Decoder, VarMap, VarMap) {
        let dev = Device::Cpu;
        let (base, adapters) = (VarMap::new(), VarMap::new());
        let d = Decoder::new(
            tiny(lora),
            VarBuilder::from_varmap(&base, DType::F32, &dev),
            Some(VarBuilder::from_varmap(&adapters, DType::F32, &dev)),
        )
        .unwrap();
        (d, base, adapters)
    }

    #[test]
    fn incremental_decoding_with_the_cache_equals_one_pass() {
        let (d, _, _) = build(false);
        let x = Tensor::randn(0f32, 1.0, (1, 10, 32), &Device::Cpu).unwrap();
        let full = d
            .forward(&x, &mut d.new_cache(), true, Mode::Training)
            .unwrap();
        let mut cache = d.new_cache();
        let a = d
            .forward(
                &x.narrow(1, 0, 6).unwrap(),
                &mut cache,
                true,
                Mode::Inference,
            )
            .unwrap();
        let b = d
            .forward(
                &x.narrow(1, 6, 4).unwrap(),
                &mut cache,
                true,
                Mode::Inference,
            )
            .unwrap();
        assert_eq!(cache.len(), 10);
        let joined = Tensor::cat(&[&a.hidden, &b.hidden], 1).unwrap();
        assert!(crate::max_abs_diff(&joined, &full.hidden) < 1e-5);
        let logits = Tensor::cat(&[a.logits.unwrap(), b.logits.unwrap()], 1).unwrap();
        assert_eq!(logits.dims(), &[1, 10, 300]);
        assert!(crate::max_abs_diff(&logits, &full.logits.unwrap()) < 1e-4);
    }

    #[test]
    fn a_prefix_lm_prefix_sees_its_future_and_the_suffix_stays_causal() {
        let (d, _, _) = build(false);
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 10, 32), &dev).unwrap();
        let mut changed = x.narrow(1, 0, 5).unwrap().to_vec3::<f32>().unwrap();
        changed[0][4][0] += 1.0;
        let y = Tensor::cat(
            &[
                Tensor::new(changed, &dev).unwrap(),
                x.narrow(1, 5, 5).unwrap(),
            ],
            1,
        )
        .unwrap();
        let run = |x: &Tensor| {
            d.forward_prefix_lm(x, &mut d.new_cache(), false, Mode::Training, 6)
                .unwrap()
                .hidden
        };
        let (a, b) = (run(&x), run(&y));
        // Position 0 sees position 4 through the bidirectional prefix.
        let first = crate::max_abs_diff(&a.narrow(1, 0, 1).unwrap(), &b.narrow(1, 0, 1).unwrap());
        assert!(
            first > 1e-4,
            "prefix position 0 ignores position 4: {first}"
        );
        // With a prefix of 6, positions 6.. depend on nothing after them: changing the last
        // position leaves position 8 as it was.
        let mut tail = x.to_vec3::<f32>().unwrap();
        tail[0][9][0] += 1.0;
        let c = run(&Tensor::new(tail, &dev).unwrap());
        let eighth = crate::max_abs_diff(&a.narrow(1, 8, 1).unwrap(), &c.narrow(1, 8, 1).unwrap());
        assert!(eighth < 1e-6, "suffix position 8 sees position 9: {eighth}");
        // A cached prefix continued causally equals the one pass.
        let mut cache = d.new_cache();
        d.forward_prefix_lm(
            &x.narrow(1, 0, 6).unwrap(),
            &mut cache,
            false,
            Mode::Inference,
            6,
        )
        .unwrap();
        let rest = d
            .forward(
                &x.narrow(1, 6, 4).unwrap(),
                &mut cache,
                false,
                Mode::Inference,
            )
            .unwrap()
            .hidden;
        let diff = crate::max_abs_diff(&rest, &a.narrow(1, 6, 4).unwrap());
        assert!(diff < 1e-4, "cached continuation differs: {diff}");
    }

    #[test]
    fn a_shared_prefix_continued_as_a_batch_equals_separate_sequences() {
        let (d, _, _) = build(true);
        let dev = Device::Cpu;
        let k = 5;
        let prefix = Tensor::randn(0f32, 1.0, (1, 12, 32), &dev).unwrap();
        let cands = Tensor::randn(0f32, 1.0, (k, 7, 32), &dev).unwrap();
        let mut cache = d.new_cache();
        d.forward(&prefix, &mut cache, false, Mode::Inference)
            .unwrap();
        let mut batch = cache.expand(k).unwrap();
        let shared = d
            .forward(&cands, &mut batch, false, Mode::Inference)
            .unwrap()
            .hidden;
        for i in 0..k {
            let seq = Tensor::cat(&[&prefix, &cands.narrow(0, i, 1).unwrap()], 1).unwrap();
            let alone = d
                .forward(&seq, &mut d.new_cache(), false, Mode::Training)
                .unwrap()
                .hidden;
            let diff = crate::max_abs_diff(
                &alone.narrow(1, 12, 7).unwrap(),
                &shared.narrow(0, i, 1).unwrap(),
            );
            assert!(diff <= 1e-4, "candidate {i}: {diff}");
        }
        // The fork left the prefix cache untouched.
        assert_eq!(cache.len(), 12);
    }

    #[test]
    fn gradients_reach_every_adapter_and_a_step_lowers_the_loss() {
        let (d, _base, adapters) = build(true);
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 6, 32), &dev).unwrap();
        let target = Tensor::randn(0f32, 1.0, (2, 6, 32), &dev).unwrap();
        let loss = |d: &Decoder| {
            let h = d
                .forward(&x, &mut d.new_cache(), false, Mode::Training)
                .unwrap()
                .hidden;
            (h - &target).unwrap().sqr().unwrap().mean_all().unwrap()
        };
        let mut opt = candle_nn::AdamW::new(
            adapters.all_vars(),
            candle_nn::ParamsAdamW {
                lr: 1e-2,
                ..Default::default()
            },
        )
        .unwrap();
        let l0 = loss(&d);
        // B starts at zero, so A's first gradient is zero by construction: one step first.
        opt.backward_step(&l0).unwrap();
        let l1 = loss(&d);
        let grads = l1.backward().unwrap();
        let data = adapters.data().lock().unwrap();
        assert_eq!(
            data.len(),
            2 * 2 * 7,
            "A and B for 7 projections in 2 layers"
        );
        for (name, var) in data.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let n: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(n > 0.0 && n.is_finite(), "{name}: {n}");
        }
        let (l0, l1): (f32, f32) = (l0.to_scalar().unwrap(), l1.to_scalar().unwrap());
        assert!(l1 < l0, "one step lowers the loss: {l0} -> {l1}");
    }
}
