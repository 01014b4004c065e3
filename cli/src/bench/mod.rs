//! Benchmarks of the real processes. Each prints one JSON object per configuration with
//! `--json`, or a table.

pub mod fabric;
pub mod instruments;
pub mod sim;
pub mod verifier;
