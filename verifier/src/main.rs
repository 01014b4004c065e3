//! `verispace-verifier`: one verifier replica.

use clap::Parser;
use tokio_util::sync::CancellationToken;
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
    let _ = CancellationToken::new();
    anyhow::bail!(
        "this build of verispace-verifier contains no verifier model, so it has nothing to serve; \
         it never answers with invented scores"
    )
}
