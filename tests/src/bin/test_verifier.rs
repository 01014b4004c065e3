//! A verifier replica serving the [`ReferenceScorer`] test double through the real replica code.

use std::time::Duration;

use clap::Parser;
use verispace_common::config::{self, ConfigArgs};
use verispace_tests::doubles::ReferenceScorer;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    config: ConfigArgs,
    /// Fixed cost of a scene encoding, in ms.
    #[arg(long, default_value_t = 2.0)]
    scene_ms: f64,
    /// Fixed cost per candidate, in ms.
    #[arg(long, default_value_t = 0.5)]
    per_candidate_ms: f64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    verispace_common::telemetry::init_tracing();
    let cli = Cli::parse();
    let config: verispace_verifier::Config = config::load(&cli.config, "VERISPACE_VERIFIER_")?;
    let scorer = ReferenceScorer {
        scene_cost: Duration::from_secs_f64(cli.scene_ms / 1e3),
        per_candidate_cost: Duration::from_secs_f64(cli.per_candidate_ms / 1e3),
    };
    let shutdown = verispace_common::telemetry::shutdown_on_signal();
    verispace_verifier::run(config, move || Ok(scorer), shutdown).await?;
    Ok(())
}
