//! `verispace-sampler`: serves a policy's candidate actions over zenoh.

use clap::Parser;
use verispace_common::config::{self, ConfigArgs};
use verispace_sampler::Config;

/// Serve candidate actions from a policy backend.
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
    let config: Config = config::load(&cli.config, "VERISPACE_SAMPLER_")?;
    if cli.config.print_config {
        print!("{}", config::to_toml(&config));
        return Ok(());
    }
    let policy = verispace_sampler::build_policy(&config)?;
    let shutdown = verispace_common::telemetry::shutdown_on_signal();
    verispace_sampler::run(config, policy, shutdown).await?;
    Ok(())
}
