//! `verispace-sim`: the embedded tabletop robot, driven by the fabric over zenoh.

use clap::Parser;
use verispace_common::config::{self, ConfigArgs};
use verispace_sim::Config;

/// Run simulated episodes whose actions come from the fabric, and report each task's success.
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
    let config: Config = config::load(&cli.config, "VERISPACE_SIM_")?;
    if cli.config.print_config {
        print!("{}", config::to_toml(&config));
        return Ok(());
    }
    let shutdown = verispace_common::telemetry::shutdown_on_signal();
    let summary = verispace_sim::run(config, shutdown).await?;
    for (task, (ok, n)) in &summary.per_task {
        println!("{task}: {ok}/{n}");
    }
    Ok(())
}
