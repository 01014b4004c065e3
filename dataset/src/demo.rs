//! The in-memory demonstration and its consistency checks.

use crate::DatasetError;

/// Number of action dimensions, `[dx, dy, dz, droll, dpitch, dyaw, gripper]` as in
/// `verispace_common::action::Action`.
pub const ACTION_DIM: usize = 7;

/// One demonstration: `N` steps of camera frames, actions and optional robot and object state.
///
/// Every per-step field holds one row per step, in step order; [`Demo::validate`] checks that
/// they agree. Images are stored row-major, top row first, exactly as the file holds them (real
/// LIBERO frames are upside down and are not flipped here).
#[derive(Clone, Debug, PartialEq)]
pub struct Demo {
    /// The language instruction of the task.
    pub instruction: String,
    /// Width of the camera frames in pixels.
    pub width: usize,
    /// Height of the camera frames in pixels.
    pub height: usize,
    /// RGB frames, `N * height * width * 3` bytes, row-major.
    pub rgb: Vec<u8>,
    /// Depth frames in metres, `N * height * width` values, row-major.
    pub depth: Option<Vec<f32>>,
    /// The action taken at each step.
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// End-effector position in the robot base frame, metres.
    pub ee_pos: Option<Vec<[f32; 3]>>,
    /// End-effector orientation in the robot base frame, quaternion `[x, y, z, w]`.
    pub ee_quat: Option<Vec<[f32; 4]>>,
    /// Gripper opening, `1.0` fully open and `0.0` fully closed.
    pub gripper: Option<Vec<f32>>,
    /// Camera intrinsics `[fx, fy, cx, cy]` in pixels.
    pub intrinsics: Option<Vec<[f32; 4]>>,
    /// Camera-to-base transforms, 4x4 row-major.
    pub extrinsics: Option<Vec<[f32; 16]>>,
    /// Names of the `M` objects whose poses `object_poses` holds; empty without privileged state.
    pub object_names: Vec<String>,
    /// Object poses `[x, y, z, qx, qy, qz, qw]` in the robot base frame, `N` rows of `M` poses.
    pub object_poses: Option<Vec<Vec<[f32; 7]>>>,
    /// Index into `object_names` of the object held at each step, if any.
    pub held: Option<Vec<Option<usize>>>,
    /// Whatever the writer attached (task, seed, success, ...); `Null` when absent.
    pub meta: serde_json::Value,
}

impl Demo {
    /// The number of steps `N`, that is the number of actions.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the demonstration has no steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The `height * width * 3` RGB bytes of step `t`.
    ///
    /// # Panics
    ///
    /// Panics if `t` is not below the number of frames in `rgb`.
    pub fn frame_rgb(&self, t: usize) -> &[u8] {
        let size = self.width * self.height * 3;
        &self.rgb[t * size..(t + 1) * size]
    }

    /// The `height * width` depth values of step `t`, if the demonstration has depth.
    ///
    /// # Panics
    ///
    /// Panics if `t` is not below the number of frames in `depth`.
    pub fn frame_depth(&self, t: usize) -> Option<&[f32]> {
        let size = self.width * self.height;
        self.depth.as_ref().map(|d| &d[t * size..(t + 1) * size])
    }

    /// Checks that every field agrees with the number of steps and the frame size.
    ///
    /// The images must hold exactly `N` frames, every optional per-step field `N` rows, every
    /// row of `object_poses` one pose per name in `object_names` (which must be empty without
    /// `object_poses`), and every held index must name one of those objects.
    ///
    /// # Errors
    ///
    /// [`DatasetError::Shape`] naming the first offending field, what it should hold and what
    /// it holds.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let n = self.len();
        let pixels = self.width * self.height;
        let frames = format!("{n} frames of {}x{}", self.height, self.width);
        check_len("rgb", self.rgb.len(), n * pixels * 3, || {
            format!("{frames}x3 bytes")
        })?;
        if let Some(depth) = &self.depth {
            check_len("depth", depth.len(), n * pixels, || {
                format!("{frames} values")
            })?;
        }
        check_rows("ee_pos", self.ee_pos.as_ref().map(Vec::len), n)?;
        check_rows("ee_quat", self.ee_quat.as_ref().map(Vec::len), n)?;
        check_rows("gripper", self.gripper.as_ref().map(Vec::len), n)?;
        check_rows("intrinsics", self.intrinsics.as_ref().map(Vec::len), n)?;
        check_rows("extrinsics", self.extrinsics.as_ref().map(Vec::len), n)?;
        check_rows("object_poses", self.object_poses.as_ref().map(Vec::len), n)?;
        check_rows("held", self.held.as_ref().map(Vec::len), n)?;
        let objects = self.object_names.len();
        match &self.object_poses {
            Some(poses) => {
                for (t, row) in poses.iter().enumerate() {
                    check_len(&format!("object_poses[{t}]"), row.len(), objects, || {
                        format!("{objects} poses, one per object name")
                    })?;
                }
            }
            None if objects > 0 => {
                return Err(DatasetError::Shape {
                    field: "object_names".into(),
                    expected: "no names without object_poses".into(),
                    found: format!("{objects} names"),
                });
            }
            None => {}
        }
        if let (Some(held), Some(_)) = (&self.held, &self.object_poses) {
            for (t, index) in held.iter().enumerate() {
                if let Some(i) = *index {
                    if i >= objects {
                        return Err(DatasetError::Shape {
                            field: format!("held[{t}]"),
                            expected: format!("an object index below {objects} or none"),
                            found: format!("index {i}"),
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// Refuses `found` elements where `expected` belong, describing them with `what`.
fn check_len(
    field: &str,
    found: usize,
    expected: usize,
    what: impl FnOnce() -> String,
) -> Result<(), DatasetError> {
    if found == expected {
        Ok(())
    } else {
        Err(DatasetError::Shape {
            field: field.into(),
            expected: format!("{expected} ({})", what()),
            found: found.to_string(),
        })
    }
}

/// Refuses an optional per-step field with other than `n` rows.
fn check_rows(field: &str, rows: Option<usize>, n: usize) -> Result<(), DatasetError> {
    match rows {
        Some(rows) if rows != n => Err(DatasetError::Shape {
            field: field.into(),
            expected: format!("{n} rows, one per step"),
            found: format!("{rows} rows"),
        }),
        _ => Ok(()),
    }
}
