//! `verispace-coordinator`: runs the robots' control steps over zenoh.

use clap::Parser;
use verispace_common::config::{self, ConfigArgs};
use verispace_coordinator::Config;

/// Coordinate sampling, verification and action selection for every robot.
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
    let config: Config = config::load(&cli.config, "VERISPACE_COORDINATOR_")?;
    if cli.config.print_config {
        print!("{}", config::to_toml(&config));
        return Ok(());
    }
    let shutdown = verispace_common::telemetry::shutdown_on_signal();
    verispace_coordinator::run(config, shutdown).await?;
    Ok(())
}
