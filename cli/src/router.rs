//! `verispace router`: a zenoh router from a `zenohd` JSON5 configuration.
//!
//! `zenohd` itself is the router to deploy on a cluster; this subcommand runs the same routing
//! code from the zenoh library, so the launcher and the demo work where `zenohd` is not
//! installed.

use std::path::Path;

use tokio_util::sync::CancellationToken;

/// Runs a router until `shutdown`; `config` is a `zenohd` JSON5 file, `listen` overrides its
/// listen endpoints when non-empty.
pub async fn run(
    config: Option<&Path>,
    listen: &[String],
    shutdown: CancellationToken,
) -> anyhow::Result<()> {
    let mut c = match config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
        None => zenoh::Config::default(),
    };
    c.insert_json5("mode", r#""router""#)
        .map_err(|e| anyhow::anyhow!("mode: {e}"))?;
    if !listen.is_empty() {
        c.insert_json5("listen/endpoints", &serde_json::to_string(listen)?)
            .map_err(|e| anyhow::anyhow!("listen/endpoints: {e}"))?;
    }
    let session = zenoh::open(c)
        .await
        .map_err(|e| anyhow::anyhow!("starting the router: {e}"))?;
    tracing::info!(zid = %session.zid(), "router running");
    shutdown.cancelled().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}
