//! `verispace-verifier`: one verifier replica.

use clap::Parser;
use verispace_common::config::{self, ConfigArgs};
use verispace_verifier::Config;

/// Serve a verifier replica over zenoh.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    config: ConfigArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    verispace_common::telemetry::init_tracing();
    let cli = Cli::parse();
    let config: Config = config::load(&cli.config, "VERISPACE_VERIFIER_")?;
    if cli.config.print_config {
        print!("{}", config::to_toml(&config));
        return Ok(());
    }
    // The replica serves a model through `verispace_verifier::run`; until the VeriSpace model
    // is part of this crate there is nothing to serve, and refusing to start is the honest
    // answer: a replica must never answer with invented scores.
    anyhow::bail!(
        "this build of verispace-verifier contains no verifier model, so it has nothing to serve; \
         it never answers with invented scores"
    )
}
