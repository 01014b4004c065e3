//! Neural building blocks that the base policy and the verifier share, written once.
//!
//! - [`vision`]: the CLIP vision tower (penultimate-layer patch tokens) and LLaVA's projector.
//! - [`text`]: the text tokenizer whose vocabulary ends with the action tokens.
//! - [`action_tokenizer`]: OpenVLA's 7-D action tokenizer (q01/q99 normalisation, 256
//!   uniform bins, the last 256 vocabulary ids).
//! - [`lora`]: a linear layer with a frozen base and a trainable low-rank update.
//! - [`policy`]: the OpenVLA-shaped base policy built from the blocks above, and its
//!   checkpoints.
//! - [`decoder`]: a Llama-style decoder that takes input embeddings, returns the hidden state
//!   and logits at every position, keeps a forkable KV cache, and carries LoRA adapters.
//! - [`seeded`]: fresh weights from a seeded generator, so that training runs repeat.
//!
//! Everything that trains uses only operations whose backward pass candle implements (the
//! "slow" RMS norm, softmax and rotary embedding), so gradients reach every trainable tensor.

pub mod action_tokenizer;
pub mod decoder;
pub mod lora;
pub mod policy;
pub mod seeded;
pub mod text;
pub mod vision;

/// The largest absolute element-wise difference of two tensors, for tests.
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar()
        .unwrap()
}
