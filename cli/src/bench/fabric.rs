//! `verispace bench fabric`: the fabric's own cost, isolated with fixed-cost instruments.
//!
//! Real processes on loopback: the `verispace-coordinator` binary, a sampler and `replicas`
//! verifier replicas running the real sampler and replica code around
//! [`instruments`](super::instruments) (20 ms per proposal; 10 ms of scene work per observation
//! plus 5 ms per candidate), and this process as the robot and the zenoh router. The robot
//! publishes 224x224 RGB-D observations in a closed loop and times each step from publication
//! to the action's arrival.
//!
//! `ideal_ms` = sampler cost + ceil(k / replicas) x per-candidate cost: the scene work hides
//! behind sampling. `floor_p50_ms` is a bare zenoh round trip of the same observation bytes to
//! a spawned echo queryable, measured in the same run.

use std::time::{Duration, Instant};

use serde::Serialize;
use zenoh::query::{ConsolidationMode, QueryTarget};

use crate::launch::{self, free_http_addr, Router, Spawned};
use verispace_common::protocol::{self, ActionMsg, DecisionRecord};
use verispace_common::{keys, Observation};

/// Fixed costs of the instruments, in ms.
pub const SAMPLER_MS: f64 = 20.0;
pub const SCENE_MS: f64 = 10.0;
pub const PER_CANDIDATE_MS: f64 = 5.0;

/// The key of the echo instrument used for `floor_p50_ms`.
pub const ECHO_KEY: &str = "verispace/bench/echo";

/// What to run.
#[derive(Clone, Debug)]
pub struct Options {
    pub ks: Vec<u32>,
    pub replicas: Vec<usize>,
    /// Measured steps per configuration (after a warm-up of 20).
    pub steps: usize,
}

/// One configuration's result, one JSON line.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub k: u32,
    pub replicas: usize,
    pub steps: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub ideal_ms: f64,
    pub p50_overhead_ms: f64,
    pub p99_overhead_ms: f64,
    pub parallel_efficiency: f64,
    pub floor_p50_ms: f64,
    /// Median time from the coordinator's request for candidates to their arrival.
    pub coordinator_sample_p50_ms: f64,
    /// Median time the coordinator spent getting every candidate scored.
    pub coordinator_verify_p50_ms: f64,
    /// Median time from the observation's arrival at the coordinator to the action's
    /// publication.
    pub coordinator_total_p50_ms: f64,
}

/// Observation the robot publishes: 224x224 RGB with f32 depth, about 350 KB encoded.
pub fn bench_observation(step: u64) -> Observation {
    launch::synthetic_observation("bench-arm", step, 224, 224)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let idx = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

fn set(args: &mut Vec<String>, kv: String) {
    args.push("--set".into());
    args.push(kv);
}

const START: Duration = Duration::from_secs(60);

/// Runs every configuration; calls `report` with each row as it completes.
pub async fn run(options: &Options, mut report: impl FnMut(&Row)) -> anyhow::Result<Vec<Row>> {
    let me = std::env::current_exe()?;
    let mut rows = Vec::new();
    for &replicas in &options.replicas {
        for &k in &options.ks {
            let router = Router::start().await;
            let mut procs: Vec<Spawned> = Vec::new();

            let http = free_http_addr();
            let mut args = vec!["bench-instrument".to_string(), "echo".to_string()];
            args.extend(router.overrides());
            set(&mut args, format!(r#"http_addr="{http}""#));
            let mut echo = Spawned::start("echo", &me, &args, http);
            launch::wait_ready(&mut echo, START)
                .await
                .map_err(anyhow::Error::msg)?;
            procs.push(echo);

            let http = free_http_addr();
            let mut args = vec![
                "bench-instrument".to_string(),
                "sampler".to_string(),
                "--cost-ms".into(),
                SAMPLER_MS.to_string(),
            ];
            args.extend(router.overrides());
            set(&mut args, format!(r#"http_addr="{http}""#));
            set(&mut args, r#"id="bench-sampler""#.into());
            set(&mut args, format!("speculate={{k={k},temperature=1.0}}"));
            let mut sampler = Spawned::start("sampler", &me, &args, http);
            launch::wait_ready(&mut sampler, START)
                .await
                .map_err(anyhow::Error::msg)?;
            procs.push(sampler);
            let http = free_http_addr();
            let mut args = router.overrides();
            set(&mut args, format!(r#"http_addr="{http}""#));
            set(&mut args, format!("k={k}"));
            set(&mut args, "step_deadline_ms=2000".into());
            set(&mut args, "temperature=1.0".into());
            let mut coordinator = Spawned::start(
                "coordinator",
                &launch::workspace_bin("verispace-coordinator"),
                &args,
                http,
            );
            // A publication reaches subscribers in the order they connected, so the processes
            // whose copy of the observation starts work on the critical path connect first:
            // the (speculating) sampler, then the coordinator, then the replicas.

            for r in 0..replicas {
                let http = free_http_addr();
                let mut args = vec![
                    "bench-instrument".to_string(),
                    "scorer".to_string(),
                    "--scene-ms".into(),
                    SCENE_MS.to_string(),
                    "--per-candidate-ms".into(),
                    PER_CANDIDATE_MS.to_string(),
                ];
                args.extend(router.overrides());
                set(&mut args, format!(r#"http_addr="{http}""#));
                set(&mut args, format!(r#"id="bench-replica-{r}""#));
                let mut p = Spawned::start(&format!("replica-{r}"), &me, &args, http);
                launch::wait_ready(&mut p, START)
                    .await
                    .map_err(anyhow::Error::msg)?;
                procs.push(p);
            }

            launch::wait_ready(&mut coordinator, START)
                .await
                .map_err(anyhow::Error::msg)?;
            wait_live_replicas(&coordinator, replicas).await?;
            procs.push(coordinator);

            let row = measure(&router, k, replicas, options.steps).await?;
            report(&row);
            rows.push(row);
            drop(procs);
            let _ = router.session.close().await;
        }
    }
    Ok(rows)
}

async fn wait_live_replicas(coordinator: &Spawned, n: usize) -> anyhow::Result<()> {
    let end = Instant::now() + START;
    while Instant::now() < end {
        if let Some((_, text)) = launch::http_get(coordinator.http, "/metrics").await {
            let live = text
                .lines()
                .find_map(|l| l.strip_prefix("verispace_live_replicas "))
                .and_then(|v| v.trim().parse::<f64>().ok());
            if live == Some(n as f64) {
                return Ok(());
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    anyhow::bail!("the coordinator did not see {n} replicas within {START:?}")
}

async fn measure(router: &Router, k: u32, replicas: usize, steps: usize) -> anyhow::Result<Row> {
    const WARMUP: usize = 20;
    let session = &router.session;
    let actions = session
        .declare_subscriber(keys::action("bench-arm"))
        .await
        .map_err(anyhow::Error::msg)?;
    let decisions = session
        .declare_subscriber(keys::decision("bench-arm"))
        .await
        .map_err(anyhow::Error::msg)?;
    let publisher = session
        .declare_publisher(keys::observation("bench-arm"))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .express(true)
        .await
        .map_err(anyhow::Error::msg)?;

    // Bare round trips of the same bytes, for the floor.
    let bytes = protocol::encode(&bench_observation(0));
    let mut floor = Vec::new();
    for i in 0..(steps.max(50) + WARMUP) {
        let t = Instant::now();
        let replies = session
            .get(ECHO_KEY)
            .payload(bytes.clone())
            .target(QueryTarget::BestMatching)
            .consolidation(ConsolidationMode::None)
            .express(true)
            .timeout(Duration::from_secs(2))
            .await
            .map_err(anyhow::Error::msg)?;
        let reply = replies
            .recv_async()
            .await
            .map_err(|_| anyhow::anyhow!("the echo instrument did not answer"))?;
        reply
            .result()
            .map_err(|e| anyhow::anyhow!("echo error: {e:?}"))?;
        if i >= WARMUP {
            floor.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }

    let mut latencies = Vec::new();
    let (mut sample_ms, mut verify_ms, mut total_ms) = (Vec::new(), Vec::new(), Vec::new());
    let mut step = 0u64;
    let mut timeouts = 0;
    while latencies.len() < steps {
        step += 1;
        let obs = protocol::encode(&bench_observation(step));
        let t = Instant::now();
        publisher.put(obs).await.map_err(anyhow::Error::msg)?;
        // With the action's arrival below, this puts the robot's side of a step in the logs
        // (`docs/experiments/step_timeline.py` lines it up with the other processes').
        tracing::debug!(
            step,
            put_ms = t.elapsed().as_secs_f64() * 1e3,
            "observation published"
        );
        let end = t + Duration::from_secs(5);
        loop {
            let left = end.saturating_duration_since(Instant::now());
            let Ok(Ok(sample)) = tokio::time::timeout(left, actions.recv_async()).await else {
                timeouts += 1;
                anyhow::ensure!(
                    timeouts < 5,
                    "no action for step {step} within 5 s, {timeouts} times"
                );
                break;
            };
            let msg: ActionMsg =
                protocol::decode(&sample.payload().to_bytes(), &Default::default())?;
            if msg.step != step {
                continue;
            }
            tracing::debug!(step, "action received");
            anyhow::ensure!(
                msg.verified && !msg.flags.degraded,
                "step {step} was not fully verified: {:?}",
                msg.flags
            );
            if step as usize > WARMUP {
                latencies.push(t.elapsed().as_secs_f64() * 1e3);
                // The decision record follows the action; it is read after the clock stops.
                let record = next_decision(&decisions, step).await?;
                sample_ms.push(record.timings.sample_ms as f64);
                verify_ms.push(record.timings.verify_ms as f64);
                total_ms.push(record.timings.total_ms as f64);
            }
            break;
        }
    }
    for v in [
        &mut latencies,
        &mut floor,
        &mut sample_ms,
        &mut verify_ms,
        &mut total_ms,
    ] {
        v.sort_by(|a, b| a.total_cmp(b));
    }
    let p50 = percentile(&latencies, 0.5);
    let p99 = percentile(&latencies, 0.99);
    let per_replica = (k as usize).div_ceil(replicas) as f64;
    let ideal = SAMPLER_MS + per_replica * PER_CANDIDATE_MS;
    let efficiency = (k as f64 * PER_CANDIDATE_MS / replicas as f64) / (p50 - SAMPLER_MS);
    let round = |v: f64| (v * 1000.0).round() / 1000.0;
    Ok(Row {
        k,
        replicas,
        steps: latencies.len(),
        p50_ms: round(p50),
        p99_ms: round(p99),
        ideal_ms: round(ideal),
        p50_overhead_ms: round(p50 - ideal),
        p99_overhead_ms: round(p99 - ideal),
        parallel_efficiency: round(efficiency),
        floor_p50_ms: round(percentile(&floor, 0.5)),
        coordinator_sample_p50_ms: round(percentile(&sample_ms, 0.5)),
        coordinator_verify_p50_ms: round(percentile(&verify_ms, 0.5)),
        coordinator_total_p50_ms: round(percentile(&total_ms, 0.5)),
    })
}

/// The decision record of `step`, skipping older ones.
async fn next_decision(
    decisions: &zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    step: u64,
) -> anyhow::Result<DecisionRecord> {
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        let left = end.saturating_duration_since(Instant::now());
        let Ok(Ok(sample)) = tokio::time::timeout(left, decisions.recv_async()).await else {
            anyhow::bail!("no decision record for step {step} within 5 s");
        };
        let record: DecisionRecord =
            protocol::decode(&sample.payload().to_bytes(), &Default::default())?;
        if record.step == step {
            return Ok(record);
        }
    }
}
