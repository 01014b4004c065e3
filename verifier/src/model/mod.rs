//! The VeriSpace verifier model. It knows nothing of zenoh; the replica serves it through
//! [`crate::Scorer`].
//!
//! - [`action`]: the learned value embedding of the candidates' action tokens.
//! - [`geometry`]: depth back-projection into the robot base frame, the per-patch 3D points,
//!   and the point-set operations of geometry-guided aggregation (farthest point sampling,
//!   ball query, voxel grouping).
//! - [`scene`]: the dual-path 3D-injected scene encoding and geometry-guided aggregation.
//! - [`prompt`]: the verification prompt template and the reasoning modes.
//! - [`objective`]: the reward head, the Bradley-Terry loss and the reasoning cross-entropy.
//! - [`text`]: the text tokenizer and the tiny configuration's own, trained here.
//! - [`verispace`]: the assembled model, with prefix-shared scoring of `k` candidates.
//! - [`checkpoint`]: strict safetensors + JSON checkpoints.
//! - [`llava`]: LLaVA-1.5-7B from sharded llava-hf safetensors as the backbone.

pub mod action;
pub mod checkpoint;
pub mod geometry;
pub mod llava;
pub mod objective;
pub mod prompt;
pub mod scene;
pub mod text;
pub mod verispace;
