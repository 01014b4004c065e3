//! Fixed-cost instruments that stand in for the models in `verispace bench fabric`, so the
//! fabric's own cost can be isolated. They belong to the benchmark harness, not the product:
//! the scores and candidates they return mean nothing.

use std::time::{Duration, Instant};

use futures::future::BoxFuture;
use futures::FutureExt;
use verispace_common::{Action, Observation};
use verispace_sampler::{Policy, PolicyError, Proposal};
use verispace_verifier::{Scored, Scorer, ScorerError};

/// Waits `d` without using a core. The thread's timer slack is lowered to 1 ns first, so the
/// wake-up lands within a few microseconds of `d` instead of the default 50 us later, which
/// would be misread as fabric overhead; spinning instead would steal the cores the fabric runs
/// on when many instruments share a machine.
pub fn precise_wait(d: Duration) {
    #[cfg(target_os = "linux")]
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
    }
    let end = Instant::now() + d;
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        if left.is_zero() {
            break;
        }
        std::thread::sleep(left);
    }
}

/// A sampler instrument: `cost` per request, `k` distinct candidates.
pub struct FixedCostPolicy {
    pub cost: Duration,
}

impl Policy for FixedCostPolicy {
    fn name(&self) -> &str {
        "fixed-cost-instrument"
    }

    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        _t: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
        let cost = self.cost;
        let step = obs.step as f32;
        async move {
            tokio::task::spawn_blocking(move || precise_wait(cost))
                .await
                .map_err(|e| PolicyError::Failed(e.to_string()))?;
            let candidates = (0..k)
                .map(|i| Action([0.001 * i as f32, 0.0001 * step, 0.0, 0.0, 0.0, 0.0, 1.0]))
                .collect();
            Ok(Proposal {
                candidates,
                skip_verification: false,
            })
        }
        .boxed()
    }
}

/// A scorer instrument: `scene_cost` per observation, `per_candidate` per candidate.
pub struct FixedCostScorer {
    pub scene_cost: Duration,
    pub per_candidate: Duration,
}

impl Scorer for FixedCostScorer {
    type Scene = ();

    fn encode_scene(&self, _obs: &Observation) -> Result<(), ScorerError> {
        precise_wait(self.scene_cost);
        Ok(())
    }

    fn score(&self, _scene: &(), candidates: &[Action]) -> Result<Scored, ScorerError> {
        precise_wait(self.per_candidate * candidates.len() as u32);
        Ok(Scored {
            scores: candidates.iter().map(|a| a.0[0]).collect(),
            reasoning: None,
        })
    }
}

/// Answers every query on `key` with one byte until `shutdown`; `/ready` once declared.
pub async fn run_echo(
    zenoh: &verispace_common::net::ZenohSettings,
    http_addr: std::net::SocketAddr,
    key: &str,
    shutdown: tokio_util::sync::CancellationToken,
) -> anyhow::Result<()> {
    let session = zenoh.open().await?;
    let queryable = session
        .declare_queryable(key)
        .await
        .map_err(anyhow::Error::msg)?;
    let (_addr, http) = verispace_common::telemetry::serve_http(
        http_addr,
        prometheus::Registry::new(),
        std::sync::Arc::new(|| true),
        shutdown.clone().cancelled_owned(),
    )
    .await?;
    loop {
        let query = tokio::select! {
            _ = shutdown.cancelled() => break,
            q = queryable.recv_async() => match q { Ok(q) => q, Err(_) => break },
        };
        if let Err(e) = query
            .reply(query.key_expr().clone(), vec![1u8])
            .express(true)
            .await
        {
            tracing::warn!(error = %e, "echo reply failed");
        }
    }
    let _ = session.close().await;
    let _ = http.await;
    Ok(())
}
