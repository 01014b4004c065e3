//! The reward head and the training losses.
//!
//! The reward head maps the decoder's final hidden state at the score position ("The quality
//! score of the robot action is") to a scalar. Training combines a Bradley-Terry preference
//! loss over candidate pairs, `-log sigma(s_w - s_l) = softplus(-(s_w - s_l))`, written with a
//! stable softplus rather than a sigmoid followed by a log, and the cross-entropy of the
//! reasoning tokens.

use candle_core::{Result, Tensor, D};
use candle_nn::{linear, linear_no_bias, Linear, Module, VarBuilder};

/// A two-layer MLP from the decoder width to one score. The output layer has no bias: the
/// Bradley-Terry loss sees only score differences, so a bias would never be trained.
pub struct RewardHead {
    fc1: Linear,
    fc2: Linear,
}

impl RewardHead {
    pub fn new(width: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(RewardHead {
            fc1: linear(width, hidden, vb.pp("fc1"))?,
            fc2: linear_no_bias(hidden, 1, vb.pp("fc2"))?,
        })
    }

    /// `[k, width]` hidden states to `[k]` scores.
    pub fn forward(&self, hidden: &Tensor) -> Result<Tensor> {
        self.fc2
            .forward(&self.fc1.forward(hidden)?.gelu()?)?
            .squeeze(D::Minus1)
    }
}

/// `softplus(x) = max(x, 0) + log(1 + exp(-|x|))`, exact and overflow-free.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Mean Bradley-Terry loss of `scores` (`[k]`) over `(winner, loser)` index pairs.
pub fn bradley_terry(scores: &Tensor, pairs: &[(u32, u32)]) -> Result<Tensor> {
    let dev = scores.device();
    let w = Tensor::from_vec(pairs.iter().map(|p| p.0).collect(), pairs.len(), dev)?;
    let l = Tensor::from_vec(pairs.iter().map(|p| p.1).collect(), pairs.len(), dev)?;
    let margin = (scores.index_select(&w, 0)? - scores.index_select(&l, 0)?)?;
    softplus(&margin.neg()?)?.mean_all()
}

/// Mean cross-entropy of `logits` (`[t, vocab]`) against `targets` (`[t]`, u32 ids), over the
/// positions where `mask` (`[t]`, 0 or 1) is 1: padding contributes nothing.
pub fn reasoning_cross_entropy(logits: &Tensor, targets: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let picked = logp.gather(&targets.unsqueeze(1)?, 1)?.squeeze(1)?;
    let count = mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
    (picked * mask)?.sum_all()?.neg()? / count as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::{Optimizer, VarMap};

    #[test]
    fn bradley_terry_matches_the_formula_and_is_stable() {
        let dev = Device::Cpu;
        let s = Tensor::new(&[2.0f32, 0.5, 0.0], &dev).unwrap();
        let loss: f32 = bradley_terry(&s, &[(0, 1)]).unwrap().to_scalar().unwrap();
        assert!((loss - (1.0f32 + (-1.5f32).exp()).ln()).abs() < 1e-6);
        // Large margins neither overflow nor lose the gradient.
        let s = Tensor::new(&[-200.0f32, 200.0], &dev).unwrap();
        let loss: f32 = bradley_terry(&s, &[(0, 1)]).unwrap().to_scalar().unwrap();
        assert!((loss - 400.0).abs() < 1e-3, "{loss}");
        let loss: f32 = bradley_terry(&s, &[(1, 0)]).unwrap().to_scalar().unwrap();
        assert!(loss >= 0.0 && loss < 1e-30 + 1e-6, "{loss}");
    }

    #[test]
    fn cross_entropy_of_uniform_logits_is_log_vocab() {
        let dev = Device::Cpu;
        let logits = Tensor::zeros((3, 10), DType::F32, &dev).unwrap();
        let targets = Tensor::new(&[1u32, 4, 9], &dev).unwrap();
        let all = Tensor::ones(3, DType::F32, &dev).unwrap();
        let ce: f32 = reasoning_cross_entropy(&logits, &targets, &all)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!((ce - 10f32.ln()).abs() < 1e-5);
    }

    #[test]
    fn masked_positions_do_not_count() {
        let dev = Device::Cpu;
        // Row 0 predicts its target confidently; row 1 (masked) is badly wrong.
        let logits = Tensor::new(&[[10f32, 0.0, 0.0], [0.0, 0.0, 10.0]], &dev).unwrap();
        let targets = Tensor::new(&[0u32, 0], &dev).unwrap();
        let mask = Tensor::new(&[1f32, 0.0], &dev).unwrap();
        let ce: f32 = reasoning_cross_entropy(&logits, &targets, &mask)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(ce < 1e-3, "{ce}");
    }

    #[test]
    fn the_head_learns_a_preference_in_one_step() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let head = RewardHead::new(8, 16, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let hidden = Tensor::randn(0f32, 1.0, (4, 8), &dev).unwrap();
        let pairs = [(0, 1), (0, 2), (3, 1), (3, 2)];
        let loss0 = bradley_terry(&head.forward(&hidden).unwrap(), &pairs).unwrap();
        let grads = loss0.backward().unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let n: f32 = grads
                .get(var.as_tensor())
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap();
            assert!(n > 0.0, "{name}");
        }
        let mut opt = candle_nn::AdamW::new(
            vm.all_vars(),
            candle_nn::ParamsAdamW {
                lr: 1e-2,
                ..Default::default()
            },
        )
        .unwrap();
        opt.backward_step(&loss0).unwrap();
        let loss1 = bradley_terry(&head.forward(&hidden).unwrap(), &pairs).unwrap();
        let (a, b): (f32, f32) = (loss0.to_scalar().unwrap(), loss1.to_scalar().unwrap());
        assert!(b < a, "{a} -> {b}");
    }
}
