//! The robot-facing wire format: MessagePack maps with named fields.
//!
//! A robot written in any language talks to the fabric with a MessagePack library and
//! `docs/protocol.md`; the test vectors in `docs/protocol/` are checked by this crate's tests
//! and by a Python decoder. The encoding rules, fixed here once:
//!
//! - every message is a map whose keys are the Rust field names, in declaration order;
//! - byte buffers (`rgb`, `depth.data`) are MessagePack `bin`, little-endian where they hold
//!   numbers; `f32` values are MessagePack `float 32`; absent optionals are `nil`;
//! - every message starts with `v`, the [`PROTOCOL_VERSION`].
//!
//! Internal messages between VeriSpace processes use [`crate::internal`] instead.

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::action::{Action, ACTION_DIM};
use crate::observation::Observation;
use crate::validate::{self, InputError, Limits};

/// Version of the robot-facing format this build speaks.
pub const PROTOCOL_VERSION: u32 = 1;

/// Per-step conditions a robot should know about before it executes an action.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepFlags {
    /// No candidate was scored in time; the action is the configured fallback.
    pub fallback: bool,
    /// Some, not all, candidates were scored in time; the selection is among those that were.
    pub degraded: bool,
    /// A newer observation from the same robot arrived while this step was in progress (on
    /// an action), or replaced this observation before its step started (on a decision record
    /// with no action).
    pub superseded: bool,
    /// The sampler's initial samples all agreed, so the candidate was sent without scoring.
    pub skipped_verification: bool,
}

/// The action to execute for one observation; published on `keys::action(robot)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionMsg {
    pub v: u32,
    pub robot: String,
    /// The step of the observation this action answers.
    pub step: u64,
    /// See [`Action`] for units and conventions.
    pub action: [f32; ACTION_DIM],
    /// Whether a verifier scored the chosen candidate.
    pub verified: bool,
    pub flags: StepFlags,
}

/// Wall-clock time spent in each stage of one step, in milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimings {
    /// Asking the sampler for candidates.
    pub sample_ms: f32,
    /// Scoring on the replicas, including re-dispatches.
    pub verify_ms: f32,
    /// Applying the selection rule (the argmax by default) or the fallback.
    pub select_ms: f32,
    /// Publishing the action message.
    pub publish_ms: f32,
    /// From the observation's arrival at the coordinator to the action's publication.
    pub total_ms: f32,
}

/// Everything the coordinator decided for one observation; published on
/// `keys::decision(robot)` right after the action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    pub v: u32,
    pub robot: String,
    pub step: u64,
    /// The candidates the sampler proposed, in its order.
    pub candidates: Vec<[f32; ACTION_DIM]>,
    /// Each candidate's score, `nil` where it was not scored.
    pub scores: Vec<Option<f32>>,
    /// The replica that scored each candidate, `nil` where none did.
    pub scored_by: Vec<Option<String>>,
    /// The verifier's generated reasoning per candidate, where it produced any.
    pub reasoning: Vec<Option<String>>,
    /// Index into `candidates` of the action sent; `nil` when a hold fallback was sent or no
    /// action was sent at all.
    pub chosen: Option<u32>,
    /// The action sent, `nil` when the observation was dropped without one.
    pub action: Option<[f32; ACTION_DIM]>,
    pub timings: StageTimings,
    pub flags: StepFlags,
    /// Why the step fell back or degraded, in words.
    pub note: Option<String>,
}

/// Sent to a robot on `keys::rejected(robot)` when its observation was refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rejection {
    pub v: u32,
    pub robot: String,
    /// The refused observation's step, when it could be read.
    pub step: Option<u64>,
    /// [`InputError::reason`].
    pub reason: String,
    /// [`InputError::field`].
    pub field: String,
    /// The full error message.
    pub message: String,
}

impl Rejection {
    pub fn new(robot: &str, step: Option<u64>, err: &InputError) -> Self {
        Rejection {
            v: PROTOCOL_VERSION,
            robot: robot.into(),
            step,
            reason: err.reason().into(),
            field: err.field().into(),
            message: err.to_string(),
        }
    }
}

/// Encodes any robot-facing message.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    rmp_serde::to_vec_named(msg).expect("robot-facing messages always serialise")
}

#[derive(Deserialize)]
struct VersionOnly {
    v: u32,
}

#[derive(Deserialize)]
struct StepOnly {
    step: u64,
}

/// Decodes a robot-facing message without validating its contents.
pub fn decode<T: DeserializeOwned>(bytes: &[u8], limits: &Limits) -> Result<T, InputError> {
    validate::check_message_size("message", bytes.len(), limits)?;
    rmp_serde::from_slice::<T>(bytes).map_err(|e| {
        // A message from a newer or older protocol may not even parse; say so precisely.
        match rmp_serde::from_slice::<VersionOnly>(bytes) {
            Ok(h) if h.v != PROTOCOL_VERSION => InputError::UnsupportedVersion {
                got: h.v,
                supported: PROTOCOL_VERSION,
            },
            _ => InputError::Malformed {
                message: e.to_string(),
            },
        }
    })
}

/// Reads the `step` of an observation that failed to decode or validate, for the rejection.
pub fn peek_step(bytes: &[u8]) -> Option<u64> {
    rmp_serde::from_slice::<StepOnly>(bytes)
        .ok()
        .map(|s| s.step)
}

/// Decodes and validates an observation published on the key of robot `robot_from_key`.
pub fn decode_observation(
    bytes: &[u8],
    robot_from_key: &str,
    limits: &Limits,
) -> Result<Observation, InputError> {
    let obs: Observation = decode(bytes, limits)?;
    validate::check_observation(&obs, limits)?;
    if obs.robot != robot_from_key {
        return Err(InputError::KeyMismatch {
            field: "robot".into(),
            value: obs.robot,
            expected: robot_from_key.into(),
        });
    }
    Ok(obs)
}

impl ActionMsg {
    pub fn action(&self) -> Action {
        Action(self.action)
    }
}
