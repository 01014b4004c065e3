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
    /// The device to run the model on: cpu, cuda or cuda:N (overrides `device`).
    #[arg(long)]
    device: Option<String>,
    /// The checkpoint directory to serve (overrides `checkpoint`).
    #[arg(long)]
    checkpoint: Option<std::path::PathBuf>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    verispace_common::telemetry::init_tracing();
    let cli = Cli::parse();
    let mut config: Config = config::load(&cli.config, "VERISPACE_VERIFIER_")?;
    if let Some(device) = cli.device {
        config.device = device;
    }
    if let Some(checkpoint) = cli.checkpoint {
        config.checkpoint = Some(checkpoint);
    }
    if cli.config.print_config {
        print!("{}", config::to_toml(&config));
        return Ok(());
    }
    let shutdown = verispace_common::telemetry::shutdown_on_signal();
    // Loading runs while /health already answers; /ready turns 200 once the model is in.
    let to_load = config.clone();
    verispace_verifier::run(
        config,
        move || verispace_verifier::load_checkpoint(&to_load),
        shutdown,
    )
    .await?;
    Ok(())
}
