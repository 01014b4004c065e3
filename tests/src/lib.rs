//! Test harness and test doubles for VeriSpace's multi-process tests.
//!
//! - [`harness`]: an in-process zenoh router on a free loopback port, spawned processes that a
//!   guard kills even when a test panics, a test robot, and metric scraping.
//! - [`doubles`]: the scoring and sampling test doubles that the `test-verifier` and
//!   `test-sampler` binaries serve through the real replica and sampler code, and a fake
//!   OpenVLA REST server. They are test doubles and never part of the product.
//! - [`fixtures`]: untrained policy and verifier checkpoints with the real layout.

pub mod doubles;
pub mod fixtures;
pub mod harness;
