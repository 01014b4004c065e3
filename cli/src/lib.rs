//! The `verispace` command's subcommands, as a library so tests can drive them.
//!
//! - [`router`]: a zenoh router for deployments without `zenohd`.
//! - [`bench`]: benchmarks that run the real processes and print JSON.
//! - [`collect`]: scripted-expert demonstrations from the simulator, written as HDF5.
//! - [`train_policy`]: behaviour cloning of the base policy on those demonstrations.
//! - [`train`]: the VeriSpace verifier on preference pairs from the base policy's samples.
//! - [`demo`]: the whole system with the simulated robot, the README's first command.
//! - [`eval`]: the paper's tables on the embedded tasks; [`plot`] draws them.
//! - [`launch`]: starting and supervising processes on one machine.
//! - [`progress`]: the progress bar, running means and warm-up schedule they share.

pub mod bench;
pub mod collect;
pub mod demo;
pub mod eval;
pub mod launch;
pub mod plot;
pub mod progress;
pub mod router;
pub mod train;
pub mod train_policy;
