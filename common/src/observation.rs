//! What a robot sends the fabric each control step.
//!
//! These types are the robot-facing wire format too: [`crate::protocol`] encodes them field by
//! field as MessagePack maps, so every field name here is part of `docs/protocol.md`.

use serde::{Deserialize, Serialize};

/// One camera frame with its depth map and calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Row-major RGB pixels, `height * width * 3` bytes.
    #[serde(with = "serde_bytes")]
    pub rgb: Vec<u8>,
    /// Depth map aligned with `rgb` (same size, same pixel grid).
    pub depth: Depth,
    /// Pinhole intrinsics of the RGB camera, in pixels.
    pub intrinsics: Intrinsics,
    /// Camera-to-robot-base transform, row-major 4x4. The camera frame is the usual optical
    /// frame: x right, y down, z forward along the optical axis.
    pub extrinsics: [f32; 16],
}

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// How depth samples are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DepthEncoding {
    /// Little-endian `f32`, metres. `0` marks a missing measurement.
    F32,
    /// Little-endian `u16` raw units; metres = value * `scale` (RealSense style). `0` marks a
    /// missing measurement.
    U16,
}

impl TryFrom<String> for DepthEncoding {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        match s.as_str() {
            "f32" => Ok(DepthEncoding::F32),
            "u16" => Ok(DepthEncoding::U16),
            other => Err(format!(
                "depth encoding must be \"f32\" or \"u16\", got {other:?}"
            )),
        }
    }
}

impl From<DepthEncoding> for String {
    fn from(e: DepthEncoding) -> String {
        match e {
            DepthEncoding::F32 => "f32".into(),
            DepthEncoding::U16 => "u16".into(),
        }
    }
}

impl DepthEncoding {
    /// Bytes per depth sample.
    pub fn sample_bytes(self) -> usize {
        match self {
            DepthEncoding::F32 => 4,
            DepthEncoding::U16 => 2,
        }
    }
}

/// A depth map, row-major, one sample per RGB pixel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Depth {
    /// Sample type of `data`.
    pub encoding: DepthEncoding,
    /// Metres per raw unit. Must be `1.0` for `f32` depth.
    pub scale: f32,
    /// `height * width` little-endian samples.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Depth {
    /// Depth in metres from `f32` samples.
    pub fn from_metres(metres: &[f32]) -> Self {
        Depth {
            encoding: DepthEncoding::F32,
            scale: 1.0,
            data: metres.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// Depth from raw `u16` samples and a metres-per-unit scale.
    pub fn from_u16(raw: &[u16], scale: f32) -> Self {
        Depth {
            encoding: DepthEncoding::U16,
            scale,
            data: raw.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// Decodes every sample to metres; `0.0` stays `0.0` (missing).
    pub fn metres(&self) -> Vec<f32> {
        match self.encoding {
            DepthEncoding::F32 => self
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            DepthEncoding::U16 => self
                .data
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 * self.scale)
                .collect(),
        }
    }
}

/// Proprioception at capture time, in the robot base frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// End-effector position, metres.
    pub ee_position: [f32; 3],
    /// End-effector orientation as a unit quaternion `[x, y, z, w]`.
    pub ee_orientation: [f32; 4],
    /// Gripper opening, `1.0` fully open and `0.0` closed (same convention as the action).
    pub gripper: f32,
}

/// One control step's observation, as the robot publishes it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Format version; see [`crate::protocol::PROTOCOL_VERSION`].
    pub v: u32,
    /// The robot's id; must equal the `{robot}` chunk of the key it is published on.
    pub robot: String,
    /// Step counter, increasing from one observation to the next; the action for this
    /// observation carries it. A robot that restarts may count from 0 again: the fabric tells
    /// the restart from a late duplicate of an old step by `stamp_ns`.
    pub step: u64,
    /// Capture time, nanoseconds since the UNIX epoch (robot clock).
    pub stamp_ns: u64,
    /// The task instruction in natural language.
    pub instruction: String,
    /// The third-person camera the policy and the verifier see.
    pub camera: Camera,
    /// An optional wrist camera, validated like `camera` when present.
    pub wrist_camera: Option<Camera>,
    /// Proprioception at capture time.
    pub state: RobotState,
}
