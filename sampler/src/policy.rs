//! The policy backends a sampler can serve, behind one trait.

use futures::future::BoxFuture;
use verispace_common::{Action, Observation};

/// What a sampler proposes for one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct Proposal {
    /// At most the requested number of candidates, in the order the policy produced them.
    pub candidates: Vec<Action>,
    /// The policy is certain: every initial sample agreed, so verification cannot change the
    /// choice and the coordinator may send the first candidate unscored.
    pub skip_verification: bool,
}

/// Why a policy could not propose.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("policy server at {url}: {message}")]
    Remote { url: String, message: String },
    #[error("policy returned an invalid action: {0}")]
    InvalidAction(String),
    #[error("policy failed: {0}")]
    Failed(String),
}

/// A source of candidate actions: a remote VLA, a native model, or a wrapper around either.
pub trait Policy: Send + Sync + 'static {
    /// A short name for logs and metrics.
    fn name(&self) -> &str;

    /// Proposes up to `k` candidates for `obs`, sampled at `temperature` (0 = greedy).
    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        temperature: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>>;
}

/// A boxed policy is a policy, so wrappers such as the augmentation take any backend.
impl Policy for Box<dyn Policy> {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        temperature: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
        (**self).propose(obs, k, temperature)
    }
}
