//! Logs, metrics and health endpoints, the same way in every process.
//!
//! Every process serves `GET /metrics` (Prometheus text format), `GET /health` (200 while the
//! process runs) and `GET /ready` (200 once it can do its job, 503 before). What "ready" means
//! is the process's own business, so it passes a probe.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;
use prometheus::{Encoder, IntCounterVec, Opts, Registry, TextEncoder};

use crate::InputError;

/// Installs the `tracing` subscriber: human-readable lines on stderr, filtered by `RUST_LOG`
/// (default `info`). Safe to call more than once.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Latency buckets in seconds, from 0.25 ms to 10 s: control steps live in the 10 ms to 1 s
/// range and the fabric's own overheads below a millisecond.
pub const LATENCY_BUCKETS: &[f64] = &[
    0.00025, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1,
    0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0,
];

/// Registers `verispace_rejected_inputs_total{reason}`, the count of inputs refused at this
/// process's boundary. Every process counts its refusals under this one name, so that one alert
/// covers the fabric, and exports every [`InputError::REASONS`] label at zero from the start.
pub fn rejected_inputs(registry: &Registry) -> IntCounterVec {
    let rejected = IntCounterVec::new(
        Opts::new(
            "verispace_rejected_inputs_total",
            "Inputs refused at this process's boundary, by reason.",
        ),
        &["reason"],
    )
    .expect("a valid metric");
    registry
        .register(Box::new(rejected.clone()))
        .expect("registered once per registry");
    for reason in InputError::REASONS {
        rejected.with_label_values(&[reason]);
    }
    rejected
}

/// Whether the process is ready; evaluated on every `/ready` request.
pub type ReadyProbe = Arc<dyn Fn() -> bool + Send + Sync>;

/// Binds `addr` and serves the three endpoints until `shutdown` resolves. Returns the bound
/// address (useful with port 0) and the server task.
pub async fn serve_http(
    addr: SocketAddr,
    registry: Registry,
    ready: ReadyProbe,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    let registry = Arc::new(registry);
    let app = Router::new()
        .route(
            "/metrics",
            get(move || {
                let registry = registry.clone();
                async move { render_metrics(&registry) }
            }),
        )
        .route("/health", get(|| async { (StatusCode::OK, "ok\n") }))
        .route(
            "/ready",
            get(move || {
                let ready = ready.clone();
                async move {
                    if ready() {
                        (StatusCode::OK, "ready\n")
                    } else {
                        (StatusCode::SERVICE_UNAVAILABLE, "not ready\n")
                    }
                }
            }),
        );
    let task = tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app)
            .with_graceful_shutdown(shutdown)
            .await
        {
            tracing::error!(error = %e, "metrics server stopped");
        }
    });
    tracing::info!(%bound, "serving /metrics, /health and /ready");
    Ok((bound, task))
}

fn render_metrics(registry: &Registry) -> impl IntoResponse {
    let mut buf = Vec::new();
    let encoder = TextEncoder::new();
    match encoder.encode(&registry.gather(), &mut buf) {
        Ok(()) => (
            StatusCode::OK,
            [(header::CONTENT_TYPE, encoder.format_type().to_string())],
            buf,
        ),
        Err(e) => (
            StatusCode::INTERNAL_SERVER_ERROR,
            [(header::CONTENT_TYPE, "text/plain".to_string())],
            e.to_string().into_bytes(),
        ),
    }
}

/// Resolves on Ctrl-C or SIGTERM, whichever comes first.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutdown requested");
}

/// A token cancelled on Ctrl-C or SIGTERM; what every binary passes to its `run`.
pub fn shutdown_on_signal() -> tokio_util::sync::CancellationToken {
    let token = tokio_util::sync::CancellationToken::new();
    let trigger = token.clone();
    tokio::spawn(async move {
        shutdown_signal().await;
        trigger.cancel();
    });
    token
}
