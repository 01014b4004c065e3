//! Which scored candidate a step executes.
//!
//! The coordinator and the offline evaluation choose with this one function, so the numbers
//! `verispace eval` reports are those of the rule the fabric runs.

use serde::{Deserialize, Serialize};

use crate::action::GRIPPER;
use crate::Action;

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
}

impl Selection {
    /// The configuration spelling (`argmax`, `gripper-majority`).
    pub fn as_str(self) -> &'static str {
        match self {
            Selection::Argmax => "argmax",
            Selection::GripperMajority => "gripper-majority",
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
            other => Err(format!(
                "selection must be argmax or gripper-majority, not {other:?}"
            )),
        }
    }
}

/// Whether `action` commands the gripper open (the target opening is above one half).
pub fn gripper_open(action: &Action) -> bool {
    action.0[GRIPPER] > 0.5
}

/// The index of the candidate `rule` chooses among those with a score (`scores[i]` belongs to
/// `candidates[i]`; `None` is a candidate nobody scored), or `None` when none was scored. Equal
/// scores go to the lower index.
pub fn select(rule: Selection, candidates: &[Action], scores: &[Option<f32>]) -> Option<usize> {
    let best_where = |keep: &dyn Fn(usize) -> bool| {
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
    };
    match rule {
        Selection::Argmax => best_where(&|_| true),
        Selection::GripperMajority => {
            let open = candidates.iter().filter(|c| gripper_open(c)).count();
            let closed = candidates.len() - open;
            let majority = match open.cmp(&closed) {
                std::cmp::Ordering::Greater => Some(true),
                std::cmp::Ordering::Less => Some(false),
                std::cmp::Ordering::Equal => None,
            };
            match majority {
                Some(side) => {
                    best_where(&|i| candidates.get(i).is_some_and(|c| gripper_open(c) == side))
                        .or_else(|| best_where(&|_| true))
                }
                None => best_where(&|_| true),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_gripper(g: f32) -> Action {
        Action::hold(g)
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

    #[test]
    fn selection_parses_its_configuration_spelling() {
        for rule in [Selection::Argmax, Selection::GripperMajority] {
            assert_eq!(rule.as_str().parse::<Selection>(), Ok(rule));
        }
        assert!("majority"
            .parse::<Selection>()
            .unwrap_err()
            .contains("argmax"));
    }
}
