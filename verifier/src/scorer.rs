//! What a replica serves: anything that scores candidate actions for an observation.
//!
//! Scoring is split the way the VeriSpace model computes it: the candidate-independent scene
//! and instruction prefix ([`Scorer::encode_scene`]) runs as soon as the robot publishes, while
//! the sampler is still sampling; only [`Scorer::score`] is left on the step's critical path.
//! Both run on blocking threads, so implementations may be plain CPU or GPU code.

use verispace_common::{Action, Observation};

/// Scores for one request.
#[derive(Clone, Debug, PartialEq)]
pub struct Scored {
    /// One score per candidate, in order; higher is better.
    pub scores: Vec<f32>,
    /// Generated reasoning per candidate, for verifiers that generate it.
    pub reasoning: Option<Vec<String>>,
}

/// Why a scorer failed.
#[derive(Debug, thiserror::Error)]
pub enum ScorerError {
    #[error("loading the verifier: {0}")]
    Load(String),
    #[error("encoding the scene: {0}")]
    Scene(String),
    #[error("scoring: {0}")]
    Score(String),
}

/// A verifier model as the serving code sees it.
pub trait Scorer: Send + Sync + 'static {
    /// The candidate-independent state computed once per observation.
    type Scene: Send + Sync + 'static;

    /// Computes the per-observation state (scene tokens, instruction prefix, KV cache).
    fn encode_scene(&self, obs: &Observation) -> Result<Self::Scene, ScorerError>;

    /// Scores `candidates` against an encoded scene: one score each, in order.
    fn score(&self, scene: &Self::Scene, candidates: &[Action]) -> Result<Scored, ScorerError>;
}

/// The VeriSpace model as a replica serves it: the scene encoding is the shared prefix.
impl Scorer for crate::model::verispace::VeriSpace {
    type Scene = crate::model::verispace::Prefix;

    fn encode_scene(&self, obs: &Observation) -> Result<Self::Scene, ScorerError> {
        self.encode_prefix(obs)
            .map_err(|e| ScorerError::Scene(e.to_string()))
    }

    fn score(&self, scene: &Self::Scene, candidates: &[Action]) -> Result<Scored, ScorerError> {
        let out = crate::model::verispace::VeriSpace::score(self, scene, candidates)
            .map_err(|e| ScorerError::Score(e.to_string()))?;
        Ok(Scored {
            scores: out.scores,
            reasoning: out.reasoning,
        })
    }
}
