//! OpenVLA's action tokenizer, so VeriSpace reads actions exactly as OpenVLA-style policies
//! write them.
//!
//! Each dimension is normalised with the training set's 1st and 99th percentiles,
//! `a_n = clip(2 (a - q01) / (q99 - q01) - 1, -1, 1)`, where the mask is set (OpenVLA leaves
//! the gripper unnormalised); `a_n` is then digitised against 256 uniform bin edges on
//! `[-1, 1]` (`b = digitize(a_n, edges)`, in `1..=256`) and becomes the token id
//! `vocab_size - b`: the last 256 ids of the vocabulary. Decoding takes the centre of the bin
//! (255 centres between the edges) and undoes the normalisation.

use serde::{Deserialize, Serialize};
use verispace_common::action::ACTION_DIM;
use verispace_common::Action;

/// Number of bins (bin edges) per dimension.
pub const BINS: usize = 256;

/// Per-dimension action statistics, stored with every checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionStats {
    pub q01: [f32; ACTION_DIM],
    pub q99: [f32; ACTION_DIM],
    /// Which dimensions are normalised (OpenVLA: all but the gripper).
    pub mask: [bool; ACTION_DIM],
}

impl ActionStats {
    /// Each dimension's range, q99 - q01, and 1 for a dimension left unnormalised (the
    /// gripper, whose opening already spans 0..1): what a difference between two actions is
    /// divided by to compare dimensions of different units.
    pub fn ranges(&self) -> [f32; ACTION_DIM] {
        std::array::from_fn(|d| self.range(d))
    }

    /// Dimension `d`'s entry of [`ActionStats::ranges`].
    pub fn range(&self, d: usize) -> f32 {
        if self.mask[d] {
            self.q99[d] - self.q01[d]
        } else {
            1.0
        }
    }
}

/// Why statistics or tokens were refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TokenizerError {
    #[error("action statistics for dimension {dim}: q01 {q01} must be finite and below q99 {q99}")]
    Stats { dim: usize, q01: f32, q99: f32 },
    #[error("vocabulary of {0} ids is too small for {BINS} action tokens")]
    Vocab(usize),
    #[error("token {token} at position {position} is not an action token (ids {first}..{vocab})")]
    NotAnAction {
        token: u32,
        position: usize,
        first: usize,
        vocab: usize,
    },
}

/// Tokenizes actions into the last [`BINS`] ids of a vocabulary.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionTokenizer {
    stats: ActionStats,
    vocab_size: usize,
    edges: Vec<f32>,
    centres: Vec<f32>,
}

impl ActionTokenizer {
    pub fn new(stats: ActionStats, vocab_size: usize) -> Result<Self, TokenizerError> {
        if vocab_size <= BINS {
            return Err(TokenizerError::Vocab(vocab_size));
        }
        for dim in 0..ACTION_DIM {
            let (q01, q99) = (stats.q01[dim], stats.q99[dim]);
            if stats.mask[dim] && !(q01.is_finite() && q99.is_finite() && q01 < q99) {
                return Err(TokenizerError::Stats { dim, q01, q99 });
            }
        }
        let edges: Vec<f32> = (0..BINS)
            .map(|i| -1.0 + 2.0 * i as f32 / (BINS - 1) as f32)
            .collect();
        let centres = edges.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        Ok(ActionTokenizer {
            stats,
            vocab_size,
            edges,
            centres,
        })
    }

    pub fn stats(&self) -> &ActionStats {
        &self.stats
    }

    /// The first action token id.
    pub fn first_id(&self) -> usize {
        self.vocab_size - BINS
    }

    /// Normalises one action to `[-1, 1]` per dimension.
    pub fn normalise(&self, a: &Action) -> [f32; ACTION_DIM] {
        let s = &self.stats;
        std::array::from_fn(|d| {
            let v = if s.mask[d] {
                2.0 * (a.0[d] - s.q01[d]) / (s.q99[d] - s.q01[d]) - 1.0
            } else {
                a.0[d]
            };
            v.clamp(-1.0, 1.0)
        })
    }

    /// The seven token ids of an action.
    pub fn encode(&self, a: &Action) -> [u32; ACTION_DIM] {
        let n = self.normalise(a);
        // numpy.digitize(x, edges) with increasing edges: the number of edges <= x, which for
        // x in [-1, 1] is in 1..=256.
        n.map(|x| {
            let b = self.edges.partition_point(|e| *e <= x).max(1);
            (self.vocab_size - b) as u32
        })
    }

    /// The normalised value in `[-1, 1]` (the centre of its bin) that the token `id` at
    /// `position` of an action stands for.
    pub fn normalised_value(&self, id: u32, position: usize) -> Result<f32, TokenizerError> {
        let t = id as usize;
        if t < self.first_id() || t >= self.vocab_size {
            return Err(TokenizerError::NotAnAction {
                token: id,
                position,
                first: self.first_id(),
                vocab: self.vocab_size,
            });
        }
        let b = (self.vocab_size - t).saturating_sub(1).min(BINS - 2);
        Ok(self.centres[b])
    }

    /// The action seven token ids stand for (bin centres, un-normalised).
    pub fn decode(&self, tokens: &[u32; ACTION_DIM]) -> Result<Action, TokenizerError> {
        let s = &self.stats;
        let mut out = [0.0; ACTION_DIM];
        for (d, &t) in tokens.iter().enumerate() {
            let n = self.normalised_value(t, d)?;
            out[d] = if s.mask[d] {
                0.5 * (n + 1.0) * (s.q99[d] - s.q01[d]) + s.q01[d]
            } else {
                n
            };
        }
        Ok(Action(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bridge_like() -> ActionStats {
        ActionStats {
            q01: [-0.03, -0.04, -0.03, -0.2, -0.2, -0.3, 0.0],
            q99: [0.03, 0.04, 0.03, 0.2, 0.2, 0.3, 1.0],
            mask: [true, true, true, true, true, true, false],
        }
    }

    #[test]
    fn tokens_are_the_last_256_ids_and_round_trip_within_half_a_bin() {
        let tok = ActionTokenizer::new(bridge_like(), 32000).unwrap();
        assert_eq!(tok.first_id(), 31744);
        let a = Action([0.01, -0.02, 0.0, 0.1, -0.05, 0.29, 1.0]);
        let ids = tok.encode(&a);
        assert!(
            ids.iter().all(|&t| (31744..32000).contains(&(t as usize))),
            "{ids:?}"
        );
        let back = tok.decode(&ids).unwrap();
        let s = bridge_like();
        for d in 0..ACTION_DIM {
            let range = if s.mask[d] { s.q99[d] - s.q01[d] } else { 2.0 };
            let half_bin = range / 255.0;
            assert!(
                (back.0[d] - a.0[d]).abs() <= half_bin + 1e-6,
                "dim {d}: {} vs {}",
                back.0[d],
                a.0[d]
            );
        }
    }

    #[test]
    fn extremes_match_openvla() {
        let tok = ActionTokenizer::new(bridge_like(), 32000).unwrap();
        // -1 falls on the first edge: digitize gives 1, token 31999. +1 gives 256, token 31744.
        let low = tok.encode(&Action([-1.0; 7]));
        let high = tok.encode(&Action([1.0; 7]));
        assert_eq!(low[0], 31999);
        assert_eq!(high[0], 31744);
        // Out-of-range values clip.
        assert_eq!(tok.encode(&Action([5.0; 7]))[0], 31744);
        assert!(tok
            .decode(&[5, 31744, 31744, 31744, 31744, 31744, 31744])
            .is_err());
    }

    #[test]
    fn bad_statistics_are_refused() {
        let mut s = bridge_like();
        s.q01[2] = 0.5;
        assert_eq!(
            ActionTokenizer::new(s, 32000).unwrap_err(),
            TokenizerError::Stats {
                dim: 2,
                q01: 0.5,
                q99: 0.03
            }
        );
        assert_eq!(
            ActionTokenizer::new(bridge_like(), 100).unwrap_err(),
            TokenizerError::Vocab(100)
        );
    }
}
