//! A sampler serving the [`ScriptedPolicy`] test double through the real sampler code.

use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use verispace_common::config::{self, ConfigArgs};
use verispace_tests::doubles::ScriptedPolicy;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    config: ConfigArgs,
    /// Fixed cost of a proposal, in ms.
    #[arg(long, default_value_t = 2.0)]
    cost_ms: f64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    verispace_common::telemetry::init_tracing();
    let cli = Cli::parse();
    let config: verispace_sampler::Config = config::load(&cli.config, "VERISPACE_SAMPLER_")?;
    let policy = Arc::new(ScriptedPolicy {
        cost: Duration::from_secs_f64(cli.cost_ms / 1e3),
    });
    let shutdown = verispace_common::telemetry::shutdown_on_signal();
    verispace_sampler::run(config, policy, shutdown).await?;
    Ok(())
}
