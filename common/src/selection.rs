//! Which scored candidate a step executes.
//!
//! The coordinator and the offline evaluation choose with this one [`Selector`], so the numbers
//! `verispace eval` reports are those of the rule the fabric runs.

use serde::{Deserialize, Serialize};

use crate::action::{ACTION_DIM, GRIPPER};
use crate::Action;

/// The dimensions the consensus rule compares candidates by: translation, yaw and gripper, the
/// ones `verispace train` labels with by default. Roll and pitch are left out because the
/// expert holds them level and the policy's sampling noise there would outweigh centimetres of
/// translation.
pub const CONSENSUS_DIMS: [usize; 5] = [0, 1, 2, 5, 6];

/// The consensus rule's weight on the samples' agreement, against 1 on the verifier's score,
/// both standardised over the step's scored candidates: equal weight, the one measured.
pub const CONSENSUS_WEIGHT: f32 = 1.0;

/// The rule that turns the verifier's scores into one chosen candidate.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// The highest score, as the paper selects.
    #[default]
    Argmax,
    /// The highest score among the candidates whose gripper command (open or closed) is the
    /// one most candidates give, so the verifier ranks the motion and the samples' vote
    /// decides the gripper, as RoboMonkey's augmentation does for its draws. A tied vote
    /// leaves every candidate in, and when no candidate of the majority was scored the rule
    /// falls back to the highest score of all.
    GripperMajority,
    /// The highest score plus the samples' agreement: each candidate's score, standardised
    /// over the scored candidates, minus its summed distance to all the step's candidates,
    /// standardised the same way ([`CONSENSUS_WEIGHT`] x). The distance is the RMSE over
    /// [`CONSENSUS_DIMS`] with each dimension divided by the base policy's range for it
    /// (`Selector::new`'s `ranges`), the distance the verifier's training labels use. A
    /// verifier that ranks only a little better than chance then breaks the ties of the
    /// samples' consensus instead of overruling it.
    Consensus,
}

impl Selection {
    /// The configuration spelling (`argmax`, `gripper-majority`).
    pub fn as_str(self) -> &'static str {
        match self {
            Selection::Argmax => "argmax",
            Selection::GripperMajority => "gripper-majority",
            Selection::Consensus => "consensus",
        }
    }
}

impl std::fmt::Display for Selection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Selection {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "argmax" => Ok(Selection::Argmax),
            "gripper-majority" => Ok(Selection::GripperMajority),
            "consensus" => Ok(Selection::Consensus),
            other => Err(format!(
                "selection must be argmax, gripper-majority or consensus, not {other:?}"
            )),
        }
    }
}

/// Whether `action` commands the gripper open (the target opening is above one half).
pub fn gripper_open(action: &Action) -> bool {
    action.0[GRIPPER] > 0.5
}

/// Why a [`Selector`] could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SelectorError {
    #[error(
        "selection consensus needs the base policy's per-dimension action ranges (action_ranges)"
    )]
    MissingRanges,
    #[error("action_ranges[{dim}] is {value}, expected a finite range above 0")]
    BadRange { dim: usize, value: f32 },
}

/// A selection rule with what it needs to choose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Selector {
    rule: Selection,
    ranges: [f32; ACTION_DIM],
}

impl Selector {
    /// The selector of `rule`. `ranges` are the base policy's per-dimension action ranges (its
    /// q99 - q01, 1 for the gripper), which [`Selection::Consensus`] needs and the other rules
    /// ignore.
    pub fn new(
        rule: Selection,
        ranges: Option<[f32; ACTION_DIM]>,
    ) -> Result<Selector, SelectorError> {
        let ranges = match (rule, ranges) {
            (Selection::Consensus, None) => return Err(SelectorError::MissingRanges),
            (_, Some(ranges)) => ranges,
            (_, None) => [1.0; ACTION_DIM],
        };
        if let Some(dim) = (0..ACTION_DIM).find(|&d| !(ranges[d].is_finite() && ranges[d] > 0.0)) {
            return Err(SelectorError::BadRange {
                dim,
                value: ranges[dim],
            });
        }
        Ok(Selector { rule, ranges })
    }

    /// The index of the candidate the rule chooses among those with a score (`scores[i]`
    /// belongs to `candidates[i]`; `None` is a candidate nobody scored), or `None` when none
    /// was scored. Equal values go to the lower index.
    pub fn select(&self, candidates: &[Action], scores: &[Option<f32>]) -> Option<usize> {
        match self.rule {
            Selection::Argmax => best_where(scores, &|_| true),
            Selection::GripperMajority => {
                let open = candidates.iter().filter(|c| gripper_open(c)).count();
                let closed = candidates.len() - open;
                let majority = match open.cmp(&closed) {
                    std::cmp::Ordering::Greater => Some(true),
                    std::cmp::Ordering::Less => Some(false),
                    std::cmp::Ordering::Equal => None,
                };
                match majority {
                    Some(side) => best_where(scores, &|i| {
                        candidates.get(i).is_some_and(|c| gripper_open(c) == side)
                    })
                    .or_else(|| best_where(scores, &|_| true)),
                    None => best_where(scores, &|_| true),
                }
            }
            Selection::Consensus => {
                best_where(&self.consensus_scores(candidates, scores), &|_| true)
            }
        }
    }

    /// What [`Selection::Consensus`] ranks the scored candidates by: each one's score,
    /// standardised over the scored candidates, less [`CONSENSUS_WEIGHT`] times its summed
    /// distance to all of `candidates`, standardised over the same ones; `None` where
    /// `scores` has none.
    pub fn consensus_scores(
        &self,
        candidates: &[Action],
        scores: &[Option<f32>],
    ) -> Vec<Option<f32>> {
        let spread = self.distances_to_others(candidates);
        let scored: Vec<usize> = (0..scores.len().min(candidates.len()))
            .filter(|&i| scores[i].is_some())
            .collect();
        let score = standardised(&scored, |i| scores[i].unwrap_or(0.0));
        let agreement = standardised(&scored, |i| spread[i]);
        let mut blended = vec![None; scores.len()];
        for (n, &i) in scored.iter().enumerate() {
            blended[i] = Some(score[n] - CONSENSUS_WEIGHT * agreement[n]);
        }
        blended
    }

    /// Each candidate's summed distance to the others, as [`Selection::Consensus`] measures
    /// it: the least is the samples' medoid.
    pub fn distances_to_others(&self, candidates: &[Action]) -> Vec<f32> {
        candidates
            .iter()
            .map(|a| candidates.iter().map(|b| self.distance(a, b)).sum())
            .collect()
    }

    /// The RMSE between `a` and `b` over [`CONSENSUS_DIMS`], each dimension divided by its
    /// range.
    pub fn distance(&self, a: &Action, b: &Action) -> f32 {
        a.scaled_rmse(b, &self.ranges, &CONSENSUS_DIMS)
    }
}

/// `value(i)` for each of `indices`, less their mean and divided by their standard deviation;
/// all zeros when they do not differ.
fn standardised(indices: &[usize], value: impl Fn(usize) -> f32) -> Vec<f32> {
    let values: Vec<f32> = indices.iter().map(|&i| value(i)).collect();
    let n = values.len().max(1) as f32;
    let mean = values.iter().sum::<f32>() / n;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n).sqrt();
    values
        .iter()
        .map(|v| if sd > 1e-6 { (v - mean) / sd } else { 0.0 })
        .collect()
}

/// The index of the highest score among the candidates `keep` admits; ties to the lower index.
fn best_where(scores: &[Option<f32>], keep: &dyn Fn(usize) -> bool) -> Option<usize> {
    scores
        .iter()
        .enumerate()
        .filter(|&(i, _)| keep(i))
        .filter_map(|(i, s)| s.map(|s| (i, s)))
        .fold(None, |best: Option<(usize, f32)>, (i, s)| match best {
            Some((_, b)) if b >= s => best,
            _ => Some((i, s)),
        })
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_gripper(g: f32) -> Action {
        Action::hold(g)
    }

    fn select(rule: Selection, c: &[Action], s: &[Option<f32>]) -> Option<usize> {
        Selector::new(rule, Some([1.0; ACTION_DIM]))
            .unwrap()
            .select(c, s)
    }

    #[test]
    fn argmax_takes_the_highest_score_and_the_lower_index_on_ties() {
        let c = vec![with_gripper(1.0); 4];
        let s = [Some(0.1), Some(0.7), None, Some(0.7)];
        assert_eq!(select(Selection::Argmax, &c, &s), Some(1));
        assert_eq!(
            select(Selection::Argmax, &c, &[None, None, None, None]),
            None
        );
    }

    #[test]
    fn gripper_majority_ranks_only_the_majority_command() {
        // Three open, one closed; the closed one scores highest.
        let c = [1.0, 0.0, 1.0, 0.9].map(with_gripper);
        let s = [Some(0.2), Some(0.9), Some(0.5), Some(0.4)];
        assert_eq!(select(Selection::Argmax, &c, &s), Some(1));
        assert_eq!(select(Selection::GripperMajority, &c, &s), Some(2));
        // A tied vote ranks everything.
        let tied = [1.0, 0.0, 0.0, 1.0].map(with_gripper);
        assert_eq!(select(Selection::GripperMajority, &tied, &s), Some(1));
        // The majority unscored: the best scored candidate of any command.
        let partial = [None, Some(0.9), None, None];
        assert_eq!(select(Selection::GripperMajority, &c, &partial), Some(1));
    }

    fn moving(dx: f32) -> Action {
        let mut a = Action::hold(1.0);
        a.0[0] = dx;
        a
    }

    #[test]
    fn consensus_weighs_the_score_against_the_samples_agreement() {
        // Four samples near 0.01 m and one outlier at 0.05 m.
        let c = [0.010, 0.011, 0.009, 0.012, 0.050].map(moving);
        let ranges = [0.1, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0];
        let consensus = Selector::new(Selection::Consensus, Some(ranges)).unwrap();
        // The outlier scores a little higher than the rest: argmax takes it, the consensus
        // does not.
        let s = [Some(0.50), Some(0.52), Some(0.49), Some(0.51), Some(0.53)];
        assert_eq!(select(Selection::Argmax, &c, &s), Some(4));
        assert_eq!(consensus.select(&c, &s), Some(1));
        // With equal scores the consensus is the medoid.
        let equal = [Some(0.5); 5];
        let spread = consensus.distances_to_others(&c);
        let medoid = (0..5).min_by(|&a, &b| spread[a].total_cmp(&spread[b]));
        assert_eq!(medoid, Some(1));
        assert_eq!(consensus.select(&c, &equal), Some(1));
        // Among the samples that agree, the score decides.
        let decisive = [Some(0.0), Some(0.0), Some(1.0), Some(0.0), Some(0.0)];
        assert_eq!(consensus.select(&c, &decisive), Some(2));
        // Unscored candidates are never chosen, and still count towards the agreement.
        let partial = [None, None, None, Some(0.0), Some(0.1)];
        assert_eq!(consensus.select(&c, &partial), Some(3));
        assert_eq!(consensus.select(&c, &[None; 5]), None);
        // Roll and pitch do not count; the ranges scale what does.
        let mut tilted = moving(0.010);
        tilted.0[3] = 5.0;
        assert_eq!(consensus.distance(&moving(0.010), &tilted), 0.0);
        let half = consensus.distance(&moving(0.0), &moving(0.05));
        assert!((half - 0.5 / 5f32.sqrt()).abs() < 1e-6, "{half}");
    }

    #[test]
    fn consensus_refuses_missing_or_bad_ranges() {
        assert_eq!(
            Selector::new(Selection::Consensus, None),
            Err(SelectorError::MissingRanges)
        );
        let mut ranges = [1.0; ACTION_DIM];
        ranges[2] = 0.0;
        assert_eq!(
            Selector::new(Selection::Consensus, Some(ranges)),
            Err(SelectorError::BadRange { dim: 2, value: 0.0 })
        );
        ranges[2] = f32::NAN;
        assert!(Selector::new(Selection::Argmax, Some(ranges)).is_err());
        assert!(Selector::new(Selection::Argmax, None).is_ok());
    }

    #[test]
    fn selection_parses_its_configuration_spelling() {
        for rule in [
            Selection::Argmax,
            Selection::GripperMajority,
            Selection::Consensus,
        ] {
            assert_eq!(rule.as_str().parse::<Selection>(), Ok(rule));
        }
        assert!("majority"
            .parse::<Selection>()
            .unwrap_err()
            .contains("consensus"));
    }
}
