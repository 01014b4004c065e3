//! Everything the VeriSpace processes agree on.
//!
//! A control step crosses four processes (robot, coordinator, sampler, verifier replicas), so
//! what they must agree on lives here and nowhere else:
//!
//! - [`action`] and [`observation`]: the domain types a robot exchanges with the fabric.
//! - [`validate`]: the limits and the one [`validate::InputError`] that every boundary returns.
//! - [`protocol`]: the robot-facing, language-neutral encoding (MessagePack, documented in
//!   `docs/protocol.md`), including the action message and the [`protocol::DecisionRecord`].
//! - [`internal`]: the bincode messages that only VeriSpace processes exchange.
//! - [`keys`]: every zenoh key expression; nothing else formats a key.
//! - [`selection`]: the rule that picks the executed candidate from the scores, shared by the
//!   coordinator and the offline evaluation.
//! - [`observation_cache`]: the per-observation work cache that lets sampler and verifier
//!   replicas start on an observation as soon as the robot publishes it.
//! - [`config`], [`net`] and [`telemetry`]: process plumbing (configuration files with overrides,
//!   the zenoh session, tracing, and the `/metrics`, `/health`, `/ready` endpoints).

pub mod action;
pub mod config;
pub mod internal;
pub mod keys;
pub mod net;
pub mod observation;
pub mod observation_cache;
pub mod protocol;
pub mod selection;
pub mod telemetry;
pub mod validate;

pub use action::Action;
pub use observation::{Camera, Depth, DepthEncoding, Intrinsics, Observation, RobotState};
pub use validate::{InputError, Limits};
