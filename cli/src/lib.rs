//! The `verispace` command's subcommands, as a library so tests can drive them.
//!
//! - [`router`]: a zenoh router for deployments without `zenohd`.
//! - [`bench`]: benchmarks that run the real processes and print JSON.
//! - [`collect`]: scripted-expert demonstrations from the simulator, written as HDF5.
//! - [`train_policy`]: behaviour cloning of the base policy on those demonstrations.
//! - [`launch`]: starting and supervising processes on one machine.

pub mod bench;
pub mod collect;
pub mod launch;
pub mod router;
pub mod train_policy;
