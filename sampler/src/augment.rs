//! RoboMonkey-style Gaussian augmentation on top of any policy.
//!
//! A VLA is expensive to sample, so a few initial samples stand for its distribution: fit a
//! per-dimension Gaussian (mean and variance) over the continuous dimensions 0-5, draw more
//! candidates from it, give every draw the gripper chosen by majority vote over the initial
//! samples, clip the draws to the configured per-dimension bounds, and drop duplicates. When
//! all initial samples agree, the policy is certain and verification is skipped.

use std::sync::Mutex;

use futures::future::BoxFuture;
use futures::FutureExt;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use verispace_common::action::GRIPPER;
use verispace_common::{Action, Observation};

use crate::policy::{Policy, PolicyError, Proposal};

/// Settings of the augmentation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Samples asked of the wrapped policy per proposal (RoboMonkey uses 5 or 9).
    pub initial_samples: usize,
    /// Lower clip bound of the draws for dimensions 0-5 (metres, radians).
    pub lower: [f32; 6],
    /// Upper clip bound of the draws for dimensions 0-5 (metres, radians).
    pub upper: [f32; 6],
    /// Two candidates closer than this in every dimension are duplicates.
    pub dedup_tolerance: f32,
    /// Initial samples this close to each other in every dimension "agree".
    pub agreement_tolerance: f32,
    /// Seed of the draws; unset draws a fresh seed at start-up.
    pub seed: Option<u64>,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        // Bounds roughly the 1st/99th percentiles of Bridge V2 deltas at 5 Hz.
        AugmentConfig {
            initial_samples: 5,
            lower: [-0.03, -0.03, -0.03, -0.25, -0.25, -0.25],
            upper: [0.03, 0.03, 0.03, 0.25, 0.25, 0.25],
            dedup_tolerance: 1e-4,
            agreement_tolerance: 1e-4,
            seed: None,
        }
    }
}

impl AugmentConfig {
    /// Checks what the augmentation needs: an initial sample, ordered bounds.
    pub fn check(&self) -> Result<(), AugmentConfigError> {
        if self.initial_samples == 0 {
            return Err(AugmentConfigError::NoInitialSamples);
        }
        for dim in 0..6 {
            if !(self.lower[dim] <= self.upper[dim]) {
                return Err(AugmentConfigError::Bounds {
                    dim,
                    lower: self.lower[dim],
                    upper: self.upper[dim],
                });
            }
        }
        Ok(())
    }

    /// Builds the candidate set of at most `k` from the initial samples, drawing from `rng`.
    pub fn augment(&self, initial: &[Action], k: usize, rng: &mut impl Rng) -> Proposal {
        let first = initial[0];
        if initial
            .iter()
            .all(|a| a.max_abs_diff(&first) <= self.agreement_tolerance)
        {
            return Proposal {
                candidates: vec![first],
                skip_verification: true,
            };
        }
        let mut candidates: Vec<Action> = Vec::with_capacity(k);
        let push_unique = |cands: &mut Vec<Action>, a: Action| {
            if cands.len() < k
                && !cands
                    .iter()
                    .any(|b| b.max_abs_diff(&a) <= self.dedup_tolerance)
            {
                cands.push(a);
            }
        };
        for a in initial {
            push_unique(&mut candidates, *a);
        }
        let n = initial.len() as f32;
        let mut normals = Vec::with_capacity(6);
        for d in 0..6 {
            let mean = initial.iter().map(|a| a.0[d]).sum::<f32>() / n;
            let var = initial.iter().map(|a| (a.0[d] - mean).powi(2)).sum::<f32>() / n;
            normals.push(Normal::new(mean, var.sqrt()).expect("finite mean, non-negative std"));
        }
        let closed = initial.iter().filter(|a| a.0[GRIPPER] < 0.5).count();
        // Ties keep the gripper open: opening is the recoverable mistake.
        let gripper = if 2 * closed > initial.len() { 0.0 } else { 1.0 };
        // Bounded: with zero variance every draw is a duplicate.
        for _ in 0..(k * 20) {
            if candidates.len() >= k {
                break;
            }
            let mut a = [0.0; 7];
            for d in 0..6 {
                a[d] = normals[d].sample(rng).clamp(self.lower[d], self.upper[d]);
            }
            a[GRIPPER] = gripper;
            push_unique(&mut candidates, Action(a));
        }
        Proposal {
            candidates,
            skip_verification: false,
        }
    }
}

/// Why an augmentation config is unusable.
#[derive(Debug, thiserror::Error)]
pub enum AugmentConfigError {
    #[error("augmentation.initial_samples must be at least 1")]
    NoInitialSamples,
    #[error(
        "augmentation bounds of dimension {dim} are not ordered: lower {lower} > upper {upper}"
    )]
    Bounds { dim: usize, lower: f32, upper: f32 },
}

/// A policy wrapped with Gaussian augmentation.
pub struct Augmented<P> {
    inner: P,
    config: AugmentConfig,
    rng: Mutex<StdRng>,
    name: String,
}

impl<P: Policy> Augmented<P> {
    pub fn new(inner: P, config: AugmentConfig) -> Result<Self, AugmentConfigError> {
        config.check()?;
        let rng = match config.seed {
            Some(s) => StdRng::seed_from_u64(s),
            None => StdRng::from_os_rng(),
        };
        let name = format!("{}+gaussian", inner.name());
        Ok(Augmented {
            inner,
            config,
            rng: Mutex::new(rng),
            name,
        })
    }

    /// Builds the candidate set from the initial samples with the wrapper's random draws.
    pub fn augment(&self, initial: &[Action], k: usize) -> Proposal {
        let mut rng = self.rng.lock().expect("rng lock");
        self.config.augment(initial, k, &mut *rng)
    }
}

impl<P: Policy> Policy for Augmented<P> {
    fn name(&self) -> &str {
        &self.name
    }

    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        temperature: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
        async move {
            let initial = self
                .inner
                .propose(obs, self.config.initial_samples, temperature)
                .await?;
            if initial.candidates.is_empty() {
                return Err(PolicyError::Failed(format!(
                    "{} returned no samples",
                    self.inner.name()
                )));
            }
            Ok(self.augment(&initial.candidates, k))
        }
        .boxed()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Never;
    impl Policy for Never {
        fn name(&self) -> &str {
            "never"
        }
        fn propose<'a>(
            &'a self,
            _: &'a Observation,
            _: usize,
            _: f32,
        ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
            async { Err(PolicyError::Failed("unused".into())) }.boxed()
        }
    }

    fn aug(seed: u64) -> Augmented<Never> {
        Augmented::new(
            Never,
            AugmentConfig {
                seed: Some(seed),
                ..Default::default()
            },
        )
        .unwrap()
    }

    #[test]
    fn agreeing_samples_skip_verification() {
        let a = Action([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let p = aug(1).augment(&[a, a, a], 8);
        assert!(p.skip_verification);
        assert_eq!(p.candidates, vec![a]);
    }

    #[test]
    fn draws_fill_k_with_unique_clipped_candidates_and_majority_gripper() {
        let initial = [
            Action([0.010, 0.0, -0.01, 0.1, 0.0, 0.0, 0.0]),
            Action([0.020, 0.01, -0.02, 0.2, 0.0, 0.0, 0.0]),
            Action([0.025, 0.02, 0.00, 0.3, 0.0, 0.0, 1.0]),
        ];
        let a = aug(7);
        let p = a.augment(&initial, 16);
        assert!(!p.skip_verification);
        assert_eq!(p.candidates.len(), 16);
        assert_eq!(&p.candidates[..3], &initial[..]);
        for (i, c) in p.candidates.iter().enumerate().skip(3) {
            assert_eq!(
                c.0[GRIPPER], 0.0,
                "majority of the initial samples is closed"
            );
            for d in 0..6 {
                assert!(
                    c.0[d] >= a.config.lower[d] && c.0[d] <= a.config.upper[d],
                    "candidate {i} dim {d}"
                );
            }
            // dims 4 and 5 have zero variance: the draws keep the mean there.
            assert_eq!(c.0[4], 0.0);
        }
        for i in 0..p.candidates.len() {
            for j in 0..i {
                assert!(p.candidates[i].max_abs_diff(&p.candidates[j]) > 1e-4);
            }
        }
        // Same seed, same draws.
        assert_eq!(aug(7).augment(&initial, 16), p);
    }

    #[test]
    fn zero_variance_cannot_loop_forever() {
        let a = Action([0.0; 7]);
        let b = Action([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        // Initial samples differ only in the gripper: dims 0-5 have no spread.
        let p = aug(3).augment(&[a, b], 8);
        assert!(!p.skip_verification);
        assert!(p.candidates.len() <= 3, "{:?}", p.candidates);
    }

    #[test]
    fn bad_bounds_are_refused() {
        let mut c = AugmentConfig::default();
        c.lower[2] = 1.0;
        assert!(matches!(
            Augmented::new(Never, c),
            Err(AugmentConfigError::Bounds { dim: 2, .. })
        ));
    }
}
