//! The VeriSpace verifier model. It knows nothing of zenoh; the replica serves it through
//! [`crate::Scorer`].
//!
//! - [`geometry`]: depth back-projection into the robot base frame, the per-patch 3D points,
//!   and the point-set operations of geometry-guided aggregation (farthest point sampling,
//!   ball query, voxel grouping).
//! - [`scene`]: the dual-path 3D-injected scene encoding and geometry-guided aggregation.

pub mod geometry;
pub mod scene;
