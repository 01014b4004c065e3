//! Input limits and the one error type every boundary returns.
//!
//! Each process validates what crosses its boundary exactly once, right after decoding, and
//! works with trusted values from then on. Every [`InputError`] names the offending field and
//! the limit it broke; [`InputError::reason`] is the stable label used in the
//! `verispace_rejected_inputs_total{reason}` counter and in rejection messages to robots.

use serde::{Deserialize, Serialize};

use crate::observation::{Camera, DepthEncoding, Observation};

/// Limits applied at every boundary. Defaults suit a 224x224 to 1280x720 RGB-D robot camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest encoded message accepted, in bytes (checked before decoding).
    pub max_message_bytes: usize,
    /// Longest instruction accepted, in UTF-8 bytes.
    pub max_instruction_bytes: usize,
    /// Largest image side accepted, in pixels.
    pub max_image_side: u32,
    /// Fewest candidates a step may ask for.
    pub min_k: u32,
    /// Most candidates a step may ask for.
    pub max_k: u32,
    /// Highest sampling temperature accepted.
    pub max_temperature: f32,
    /// Longest robot, sampler or replica id accepted, in bytes.
    pub max_id_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 16 << 20,
            max_instruction_bytes: 1024,
            max_image_side: 4096,
            min_k: 1,
            max_k: 64,
            max_temperature: 5.0,
            max_id_bytes: 64,
        }
    }
}

/// Why an input was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error, Serialize, Deserialize)]
pub enum InputError {
    #[error("malformed message: {message}")]
    Malformed { message: String },
    #[error(
        "unsupported format version {got} in field `v`; this build speaks version {supported}"
    )]
    UnsupportedVersion { got: u32, supported: u32 },
    #[error("field `{field}` is {size} bytes, over the limit of {limit}")]
    TooLarge {
        field: String,
        size: usize,
        limit: usize,
    },
    #[error("field `{field}` has {got} elements, expected {expected}")]
    SizeMismatch {
        field: String,
        expected: usize,
        got: usize,
    },
    #[error("field `{field}` holds a non-finite value at element {index}")]
    NonFinite { field: String, index: usize },
    #[error("field `{field}` is {value}, outside the allowed range {allowed}")]
    OutOfRange {
        field: String,
        value: String,
        allowed: String,
    },
    #[error("field `{field}` must not be empty")]
    Empty { field: String },
    #[error("field `{field}` is {value:?}, which is not a valid id (1 to {max_bytes} bytes of A-Z a-z 0-9 _ - .)")]
    InvalidId {
        field: String,
        value: String,
        max_bytes: usize,
    },
    #[error("field `{field}` is {value:?}, but the key expression says {expected:?}")]
    KeyMismatch {
        field: String,
        value: String,
        expected: String,
    },
}

impl InputError {
    /// Every value [`InputError::reason`] can return, so counters can be exported at zero.
    pub const REASONS: &'static [&'static str] = &[
        "malformed",
        "version",
        "too_large",
        "size_mismatch",
        "non_finite",
        "out_of_range",
        "empty",
        "invalid_id",
        "key_mismatch",
    ];

    /// A short, stable label for metrics and rejection messages.
    pub fn reason(&self) -> &'static str {
        match self {
            InputError::Malformed { .. } => "malformed",
            InputError::UnsupportedVersion { .. } => "version",
            InputError::TooLarge { .. } => "too_large",
            InputError::SizeMismatch { .. } => "size_mismatch",
            InputError::NonFinite { .. } => "non_finite",
            InputError::OutOfRange { .. } => "out_of_range",
            InputError::Empty { .. } => "empty",
            InputError::InvalidId { .. } => "invalid_id",
            InputError::KeyMismatch { .. } => "key_mismatch",
        }
    }

    /// The field this error is about, or `""` for an undecodable message.
    pub fn field(&self) -> &str {
        match self {
            InputError::Malformed { .. } => "",
            InputError::UnsupportedVersion { .. } => "v",
            InputError::TooLarge { field, .. }
            | InputError::SizeMismatch { field, .. }
            | InputError::NonFinite { field, .. }
            | InputError::OutOfRange { field, .. }
            | InputError::Empty { field }
            | InputError::InvalidId { field, .. }
            | InputError::KeyMismatch { field, .. } => field,
        }
    }
}

/// Checks that `len` bytes fit the message limit; call before decoding.
pub fn check_message_size(field: &str, len: usize, limits: &Limits) -> Result<(), InputError> {
    if len > limits.max_message_bytes {
        return Err(InputError::TooLarge {
            field: field.into(),
            size: len,
            limit: limits.max_message_bytes,
        });
    }
    Ok(())
}

/// Checks an id that becomes a key-expression chunk: non-empty, short, and free of the
/// characters zenoh gives meaning to (`/ * $ ? # @`).
pub fn check_id(field: &str, id: &str, limits: &Limits) -> Result<(), InputError> {
    let ok = !id.is_empty()
        && id.len() <= limits.max_id_bytes
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.');
    if ok {
        Ok(())
    } else {
        Err(InputError::InvalidId {
            field: field.into(),
            value: id.chars().take(80).collect(),
            max_bytes: limits.max_id_bytes,
        })
    }
}

/// Checks the number of candidates a step asks for.
pub fn check_k(k: u32, limits: &Limits) -> Result<(), InputError> {
    if k < limits.min_k || k > limits.max_k {
        return Err(InputError::OutOfRange {
            field: "k".into(),
            value: k.to_string(),
            allowed: format!("[{}, {}]", limits.min_k, limits.max_k),
        });
    }
    Ok(())
}

/// Checks a sampling temperature.
pub fn check_temperature(t: f32, limits: &Limits) -> Result<(), InputError> {
    if !t.is_finite() {
        return Err(InputError::NonFinite {
            field: "temperature".into(),
            index: 0,
        });
    }
    if !(0.0..=limits.max_temperature).contains(&t) {
        return Err(InputError::OutOfRange {
            field: "temperature".into(),
            value: t.to_string(),
            allowed: format!("[0, {}]", limits.max_temperature),
        });
    }
    Ok(())
}

fn check_finite(field: &str, values: &[f32]) -> Result<(), InputError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(InputError::NonFinite {
            field: field.into(),
            index,
        }),
        None => Ok(()),
    }
}

fn check_camera(prefix: &str, cam: &Camera, limits: &Limits) -> Result<(), InputError> {
    let f = |name: &str| format!("{prefix}.{name}");
    for (name, side) in [("width", cam.width), ("height", cam.height)] {
        if side == 0 || side > limits.max_image_side {
            return Err(InputError::OutOfRange {
                field: f(name),
                value: side.to_string(),
                allowed: format!("[1, {}]", limits.max_image_side),
            });
        }
    }
    let pixels = cam.width as usize * cam.height as usize;
    if cam.rgb.len() != pixels * 3 {
        return Err(InputError::SizeMismatch {
            field: f("rgb"),
            expected: pixels * 3,
            got: cam.rgb.len(),
        });
    }
    let depth = &cam.depth;
    let expected = pixels * depth.encoding.sample_bytes();
    if depth.data.len() != expected {
        return Err(InputError::SizeMismatch {
            field: f("depth.data"),
            expected,
            got: depth.data.len(),
        });
    }
    match depth.encoding {
        DepthEncoding::F32 => {
            if depth.scale != 1.0 {
                return Err(InputError::OutOfRange {
                    field: f("depth.scale"),
                    value: depth.scale.to_string(),
                    allowed: "1.0 for f32 depth".into(),
                });
            }
            for (i, b) in depth.data.chunks_exact(4).enumerate() {
                let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                if !v.is_finite() {
                    return Err(InputError::NonFinite {
                        field: f("depth.data"),
                        index: i,
                    });
                }
                if v < 0.0 {
                    return Err(InputError::OutOfRange {
                        field: f("depth.data"),
                        value: format!("{v} at element {i}"),
                        allowed: ">= 0 metres (0 marks a missing sample)".into(),
                    });
                }
            }
        }
        DepthEncoding::U16 => {
            if !depth.scale.is_finite() || depth.scale <= 0.0 {
                return Err(InputError::OutOfRange {
                    field: f("depth.scale"),
                    value: depth.scale.to_string(),
                    allowed: "a finite number of metres per unit > 0".into(),
                });
            }
        }
    }
    let k = &cam.intrinsics;
    check_finite(&f("intrinsics"), &[k.fx, k.fy, k.cx, k.cy])?;
    for (name, v) in [("intrinsics.fx", k.fx), ("intrinsics.fy", k.fy)] {
        if v <= 0.0 {
            return Err(InputError::OutOfRange {
                field: f(name),
                value: v.to_string(),
                allowed: "> 0 pixels".into(),
            });
        }
    }
    check_finite(&f("extrinsics"), &cam.extrinsics)?;
    check_rigid(&f("extrinsics"), &cam.extrinsics)
}

/// A camera-to-base transform must be rigid: orthonormal rotation, last row `0 0 0 1`.
fn check_rigid(field: &str, m: &[f32; 16]) -> Result<(), InputError> {
    const TOL: f32 = 1e-3;
    let bottom_ok =
        m[12].abs() < TOL && m[13].abs() < TOL && m[14].abs() < TOL && (m[15] - 1.0).abs() < TOL;
    let col = |c: usize| [m[c], m[4 + c], m[8 + c]];
    let dot = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut rotation_ok = true;
    for i in 0..3 {
        for j in 0..3 {
            let want = if i == j { 1.0 } else { 0.0 };
            rotation_ok &= (dot(col(i), col(j)) - want).abs() < TOL;
        }
    }
    if bottom_ok && rotation_ok {
        Ok(())
    } else {
        Err(InputError::OutOfRange {
            field: field.into(),
            value: format!("{m:?}"),
            allowed: "a rigid transform (orthonormal rotation, last row 0 0 0 1, tolerance 1e-3)"
                .into(),
        })
    }
}

/// Validates a decoded observation against `limits`.
pub fn check_observation(obs: &Observation, limits: &Limits) -> Result<(), InputError> {
    if obs.v != crate::protocol::PROTOCOL_VERSION {
        return Err(InputError::UnsupportedVersion {
            got: obs.v,
            supported: crate::protocol::PROTOCOL_VERSION,
        });
    }
    check_id("robot", &obs.robot, limits)?;
    if obs.instruction.trim().is_empty() {
        return Err(InputError::Empty {
            field: "instruction".into(),
        });
    }
    if obs.instruction.len() > limits.max_instruction_bytes {
        return Err(InputError::TooLarge {
            field: "instruction".into(),
            size: obs.instruction.len(),
            limit: limits.max_instruction_bytes,
        });
    }
    check_camera("camera", &obs.camera, limits)?;
    if let Some(wrist) = &obs.wrist_camera {
        check_camera("wrist_camera", wrist, limits)?;
    }
    let s = &obs.state;
    check_finite("state.ee_position", &s.ee_position)?;
    check_finite("state.ee_orientation", &s.ee_orientation)?;
    let norm = s.ee_orientation.iter().map(|v| v * v).sum::<f32>().sqrt();
    if (norm - 1.0).abs() > 1e-2 {
        return Err(InputError::OutOfRange {
            field: "state.ee_orientation".into(),
            value: format!("a quaternion of norm {norm}"),
            allowed: "a unit quaternion (norm within 0.01 of 1)".into(),
        });
    }
    check_finite("state.gripper", &[s.gripper])?;
    if !(0.0..=1.0).contains(&s.gripper) {
        return Err(InputError::OutOfRange {
            field: "state.gripper".into(),
            value: s.gripper.to_string(),
            allowed: "[0, 1]".into(),
        });
    }
    Ok(())
}
