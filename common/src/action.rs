//! The 7-D end-effector action every policy proposes and every robot executes.

use serde::{Deserialize, Serialize};

/// Number of action dimensions.
pub const ACTION_DIM: usize = 7;

/// Index of the gripper dimension.
pub const GRIPPER: usize = 6;

/// One control step's command, `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, expressed in the
/// robot base frame (the frame the observation's camera extrinsics map into).
///
/// - `dx, dy, dz`: translation of the end effector during this step, in metres.
/// - `droll, dpitch, dyaw`: rotation of the end effector during this step, as extrinsic XYZ
///   Euler angle increments in radians about the base frame's axes.
/// - `gripper`: the absolute target opening, `1.0` fully open and `0.0` fully closed (the
///   OpenVLA/Bridge convention), not a delta.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Action(pub [f32; ACTION_DIM]);

impl Action {
    /// The action that leaves the arm where it is and keeps the gripper at `gripper`.
    pub fn hold(gripper: f32) -> Self {
        let mut a = [0.0; ACTION_DIM];
        a[GRIPPER] = gripper;
        Action(a)
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.0.iter().all(|v| v.is_finite())
    }

    /// The largest per-dimension absolute difference to `other`.
    pub fn max_abs_diff(&self, other: &Action) -> f32 {
        self.0
            .iter()
            .zip(other.0.iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }

    /// The RMSE between `self` and `other` over the dimensions `dims`, each difference divided
    /// by that dimension's entry of `ranges`, so that no dimension's units dominate: the
    /// distance the verifier's training labels and the `consensus` selection rule use.
    pub fn scaled_rmse(&self, other: &Action, ranges: &[f32; ACTION_DIM], dims: &[usize]) -> f32 {
        let sum: f32 = dims
            .iter()
            .map(|&d| ((self.0[d] - other.0[d]) / ranges[d]).powi(2))
            .sum();
        (sum / dims.len().max(1) as f32).sqrt()
    }
}

impl From<[f32; ACTION_DIM]> for Action {
    fn from(v: [f32; ACTION_DIM]) -> Self {
        Action(v)
    }
}
