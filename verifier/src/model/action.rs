//! The candidate's action tokens as the decoder reads them.
//!
//! A candidate enters the prompt as its seven action-token ids (OpenVLA's tokenizer, the last
//! 256 ids of the vocabulary). The decoder's embeddings of those ids come from the base model
//! and stay frozen, and nothing in them says that bin 120 lies between bins 119 and 121: in
//! the tiny configuration, whose decoder comes from the base policy, the cosine similarity of
//! neighbouring bins' input embeddings is about 0.01, no more than that of distant bins. A
//! verifier that must tell a 1 cm move from a 3 cm one cannot learn that from a few thousand
//! preference pairs when every bin is an unrelated vector. [`ActionValueEncoder`] therefore
//! adds to each token's embedding a learned function of the value the token stands for:
//! sine-cosine features of the bin's normalised value at `frequencies` octaves, and which of
//! the seven dimensions it is, through a two-layer MLP. The token ids themselves are
//! unchanged, so the prompt stays OpenVLA's.

use candle_core::{Device, Result, Tensor};
use candle_nn::{linear, Linear, Module, VarBuilder};
use verispace_common::action::ACTION_DIM;
use verispace_nn::action_tokenizer::ActionTokenizer;

/// Features of one token: the value, its sines and cosines, and the one-hot dimension.
fn feature_width(frequencies: usize) -> usize {
    1 + 2 * frequencies + ACTION_DIM
}

/// The learned value embedding of action tokens (see the module's documentation).
pub struct ActionValueEncoder {
    frequencies: usize,
    fc1: Linear,
    fc2: Linear,
}

impl ActionValueEncoder {
    /// An encoder into `width` (the decoder's hidden size) with `frequencies` octaves.
    pub fn new(frequencies: usize, width: usize, vb: VarBuilder) -> Result<Self> {
        Ok(ActionValueEncoder {
            frequencies,
            fc1: linear(feature_width(frequencies), width, vb.pp("fc1"))?,
            fc2: linear(width, width, vb.pp("fc2"))?,
        })
    }

    /// The features of each candidate's seven tokens, `[k, 7, features]`, from the value
    /// each token stands for (the centre of its bin, normalised to `[-1, 1]`), so that the
    /// verifier reads exactly what the tokens say.
    fn features(
        &self,
        tokenizer: &ActionTokenizer,
        tokens: &[[u32; ACTION_DIM]],
        device: &Device,
    ) -> Result<Tensor> {
        let width = feature_width(self.frequencies);
        let mut out = Vec::with_capacity(tokens.len() * ACTION_DIM * width);
        for ids in tokens {
            for (d, &id) in ids.iter().enumerate() {
                let v = tokenizer
                    .normalised_value(id, d)
                    .map_err(candle_core::Error::msg)?;
                out.push(v);
                for m in 0..self.frequencies {
                    let phase = std::f32::consts::PI * (1 << m) as f32 * v;
                    out.push(phase.sin());
                    out.push(phase.cos());
                }
                out.extend((0..ACTION_DIM).map(|j| if j == d { 1.0 } else { 0.0 }));
            }
        }
        Tensor::from_vec(out, (tokens.len(), ACTION_DIM, width), device)
    }

    /// What to add to the embeddings of the candidates' action tokens (`[k]` rows of seven
    /// ids), `[k, 7, width]`.
    pub fn forward(
        &self,
        tokenizer: &ActionTokenizer,
        tokens: &[[u32; ACTION_DIM]],
        device: &Device,
    ) -> Result<Tensor> {
        let x = self.features(tokenizer, tokens, device)?;
        self.fc2.forward(&self.fc1.forward(&x)?.gelu()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;
    use verispace_common::Action;
    use verispace_nn::action_tokenizer::ActionStats;

    fn tokenizer() -> ActionTokenizer {
        ActionTokenizer::new(
            ActionStats {
                q01: [-0.03, -0.03, -0.03, -0.01, -0.01, -0.25, 0.0],
                q99: [0.03, 0.03, 0.03, 0.01, 0.01, 0.25, 1.0],
                mask: [true, true, true, true, true, true, false],
            },
            1000,
        )
        .unwrap()
    }

    /// A freshly initialised encoder (its weights live as long as the encoder's tensors do).
    fn encoder(frequencies: usize, width: usize) -> ActionValueEncoder {
        let weights = VarMap::new();
        let vb = VarBuilder::from_varmap(&weights, DType::F32, &Device::Cpu);
        ActionValueEncoder::new(frequencies, width, vb).unwrap()
    }

    #[test]
    fn features_carry_the_quantised_value_and_the_dimension() {
        let enc = encoder(3, 16);
        let tok = tokenizer();
        let a = Action([0.03, -0.03, 0.0, 0.0, 0.0, 0.125, 1.0]);
        let f = enc.features(&tok, &[tok.encode(&a)], &Device::Cpu).unwrap();
        assert_eq!(f.dims(), &[1, 7, feature_width(3)]);
        let rows: Vec<Vec<f32>> = f.squeeze(0).unwrap().to_vec2().unwrap();
        // The value is the bin centre's, within a bin (2/255) of the normalised action.
        for (d, want) in [(0, 1.0), (1, -1.0), (2, 0.0), (5, 0.5), (6, 1.0)] {
            assert!(
                (rows[d][0] - want).abs() <= 2.0 / 255.0,
                "dim {d}: {}",
                rows[d][0]
            );
        }
        // The first octave is sin(pi v), cos(pi v) of that value.
        let v = rows[5][0];
        assert!((rows[5][1] - (std::f32::consts::PI * v).sin()).abs() < 1e-6);
        assert!((rows[5][2] - (std::f32::consts::PI * v).cos()).abs() < 1e-6);
        // One-hot dimension at the end.
        for (d, row) in rows.iter().enumerate() {
            let onehot = &row[row.len() - ACTION_DIM..];
            assert_eq!(onehot.iter().sum::<f32>(), 1.0);
            assert_eq!(onehot[d], 1.0);
        }
    }

    #[test]
    fn neighbouring_bins_embed_closer_than_distant_ones() {
        let enc = encoder(4, 32);
        let tok = tokenizer();
        // Twenty translations across the first half of the range, each beside its neighbour
        // one bin (0.24 mm) up and a value half the range (3 cm) up.
        let at = |dx: f32| Action([dx, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let starts: Vec<f32> = (0..20).map(|i| -0.03 + 0.0015 * i as f32).collect();
        let embed = |offset: f32| -> Vec<Vec<f32>> {
            let tokens: Vec<_> = starts.iter().map(|x| tok.encode(&at(x + offset))).collect();
            let out = enc.forward(&tok, &tokens, &Device::Cpu).unwrap();
            out.narrow(1, 0, 1)
                .unwrap()
                .squeeze(1)
                .unwrap()
                .to_vec2()
                .unwrap()
        };
        let (here, next, far) = (embed(0.0), embed(0.06 / 255.0), embed(0.03));
        let mean_distance = |a: &[Vec<f32>], b: &[Vec<f32>]| -> f32 {
            let total: f32 = a
                .iter()
                .zip(b)
                .map(|(p, q)| {
                    p.iter()
                        .zip(q)
                        .map(|(x, y)| (x - y) * (x - y))
                        .sum::<f32>()
                        .sqrt()
                })
                .sum();
            total / a.len() as f32
        };
        let (near, distant) = (mean_distance(&here, &next), mean_distance(&here, &far));
        assert!(near < 0.5 * distant, "{near} vs {distant}");
    }
}
