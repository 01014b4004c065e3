//! Messages exchanged only between VeriSpace processes, encoded with bincode.
//!
//! Every payload starts with a two-byte little-endian [`INTERNAL_VERSION`], so a mixed
//! deployment fails loudly instead of misreading bytes.

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::action::Action;

/// Version of the internal format.
pub const INTERNAL_VERSION: u16 = 2;

/// Coordinator to sampler: propose `k` candidates for robot `robot`'s observation `step`.
/// The sampler has the observation from the robot's own publication (or fetches it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleRequest {
    pub robot: String,
    pub step: u64,
    pub k: u32,
    pub temperature: f32,
    /// When set, the sampler also publishes the reply's candidates as a [`CandidateSet`] with
    /// this tag on [`crate::keys::candidates`], for the replicas the coordinator has already
    /// given their shares (see [`PublishedShare`]).
    pub publish_tag: Option<u64>,
}

/// Sampler to every replica, on [`crate::keys::candidates`]: the candidates it returned for
/// robot `robot`'s step `step`, under the tag of the request, so that replicas holding a
/// [`PublishedShare`] score them without a second hop through the coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CandidateSet {
    pub robot: String,
    pub step: u64,
    /// The request's `publish_tag`: tells this set apart from another coordinator's request
    /// for the same step.
    pub tag: u64,
    pub candidates: Vec<Action>,
    /// The reply's `skip_verification`: nobody will read the scores.
    pub skip_verification: bool,
}

/// Sampler to coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleReply {
    /// At most `k` distinct candidates.
    pub candidates: Vec<Action>,
    /// Every initial sample agreed, so scoring cannot change the choice.
    pub skip_verification: bool,
}

/// One candidate with its index in the step's candidate set.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndexedAction {
    pub index: u32,
    pub action: Action,
}

/// Coordinator to replica: score these candidates for robot `robot`'s observation `step`.
/// The replica has encoded the scene from the robot's publication (or fetches it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScoreRequest {
    pub robot: String,
    pub step: u64,
    /// The candidates to score; empty when `published` names them instead.
    pub candidates: Vec<IndexedAction>,
    /// Candidates `start..end` of the [`CandidateSet`] the sampler will publish: sent when the
    /// step starts, before the candidates exist.
    pub published: Option<PublishedShare>,
}

/// A replica's share of a candidate set not yet published.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PublishedShare {
    /// The set's tag ([`SampleRequest::publish_tag`]).
    pub tag: u64,
    /// The first index of the share.
    pub start: u32,
    /// One past the last index of the share.
    pub end: u32,
    /// How long the replica should wait for the set, in milliseconds: the time left in the
    /// step.
    pub wait_ms: u32,
}

/// Replica to coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScoreReply {
    pub replica: String,
    /// One score per requested candidate, in request order; higher is better.
    pub scores: Vec<f32>,
    /// Generated reasoning per candidate, when the verifier produces it.
    pub reasoning: Option<Vec<String>>,
    /// Time this request waited for the scene encoding, in milliseconds.
    pub scene_wait_ms: f32,
    /// Time spent scoring the candidates, in milliseconds.
    pub score_ms: f32,
    /// Whether the replica had to fetch the observation from the coordinator.
    pub fetched_observation: bool,
}

/// The payload of an error reply to any internal query.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    /// A stable label, such as an `InputError::reason` or `"model"`.
    pub kind: String,
    pub message: String,
}

/// Why an internal payload could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("internal message too short to carry a version")]
    Truncated,
    #[error("internal message version {got}, this build speaks {supported}")]
    Version { got: u16, supported: u16 },
    #[error("internal message malformed: {0}")]
    Bincode(#[from] bincode::Error),
}

pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut out = INTERNAL_VERSION.to_le_bytes().to_vec();
    bincode::serialize_into(&mut out, msg).expect("internal messages always serialise");
    out
}

pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, DecodeError> {
    if bytes.len() < 2 {
        return Err(DecodeError::Truncated);
    }
    let got = u16::from_le_bytes([bytes[0], bytes[1]]);
    if got != INTERNAL_VERSION {
        return Err(DecodeError::Version {
            got,
            supported: INTERNAL_VERSION,
        });
    }
    Ok(bincode::deserialize(&bytes[2..])?)
}
