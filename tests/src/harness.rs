//! Running real VeriSpace processes on loopback, with every wait bounded.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use verispace_common::protocol::{self, ActionMsg, DecisionRecord, Rejection};
use verispace_common::{keys, Observation};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

pub use verispace_cli::launch::{
    free_http_addr, free_port, http_get, metric, synthetic_observation as test_observation,
    workspace_bin, Router, Spawned,
};

/// Waits for `/ready`, failing the test with the process's log otherwise.
pub async fn wait_ready(p: &mut Spawned, timeout: Duration) {
    if let Err(e) = verispace_cli::launch::wait_ready(p, timeout).await {
        panic!("{e}");
    }
}

/// One get to one queryable: the first reply's payload, or its error payload.
pub async fn query_once(
    session: &zenoh::Session,
    key: String,
    payload: Vec<u8>,
) -> Result<Vec<u8>, Vec<u8>> {
    use zenoh::query::{ConsolidationMode, QueryTarget};
    let replies = session
        .get(key)
        .payload(payload)
        .target(QueryTarget::BestMatching)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(3))
        .await
        .expect("the query is sent");
    let reply = tokio::time::timeout(Duration::from_secs(4), replies.recv_async())
        .await
        .expect("a reply within the query timeout")
        .expect("a reply");
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(err) => Err(err.payload().to_bytes().into_owned()),
    }
}

/// The index the coordinator must choose: the highest score, the lowest index on ties.
pub fn argmax(scores: &[Option<f32>]) -> usize {
    (0..scores.len())
        .max_by(|&a, &b| {
            scores[a]
                .partial_cmp(&scores[b])
                .expect("finite scores")
                .then(b.cmp(&a))
        })
        .expect("at least one candidate")
}

/// Scrapes `/metrics`.
pub async fn scrape(p: &Spawned) -> String {
    http_get(p.http, "/metrics")
        .await
        .map(|(_, body)| body)
        .unwrap_or_default()
}

/// A robot client on a zenoh session, speaking only the robot-facing protocol.
pub struct TestRobot {
    pub id: String,
    session: zenoh::Session,
    actions: Subscriber<FifoChannelHandler<Sample>>,
    decisions: Subscriber<FifoChannelHandler<Sample>>,
    rejections: Subscriber<FifoChannelHandler<Sample>>,
}

impl TestRobot {
    pub async fn new(session: &zenoh::Session, id: &str) -> TestRobot {
        TestRobot {
            id: id.into(),
            session: session.clone(),
            actions: session.declare_subscriber(keys::action(id)).await.unwrap(),
            decisions: session
                .declare_subscriber(keys::decision(id))
                .await
                .unwrap(),
            rejections: session
                .declare_subscriber(keys::rejected(id))
                .await
                .unwrap(),
        }
    }

    pub async fn publish(&self, obs: &Observation) {
        self.publish_raw(protocol::encode(obs)).await;
    }

    pub async fn publish_raw(&self, bytes: Vec<u8>) {
        // As the simulated robot does: a dropped frame would stall the step (see sim's robot).
        self.session
            .put(keys::observation(&self.id), bytes)
            .congestion_control(CongestionControl::Block)
            .await
            .unwrap();
    }

    async fn next<T: serde::de::DeserializeOwned>(
        sub: &Subscriber<FifoChannelHandler<Sample>>,
        timeout: Duration,
    ) -> Option<T> {
        let sample = tokio::time::timeout(timeout, sub.recv_async())
            .await
            .ok()?
            .ok()?;
        Some(
            protocol::decode(&sample.payload().to_bytes(), &Default::default())
                .expect("fabric messages decode"),
        )
    }

    pub async fn next_action(&self, timeout: Duration) -> Option<ActionMsg> {
        Self::next(&self.actions, timeout).await
    }

    pub async fn next_decision(&self, timeout: Duration) -> Option<DecisionRecord> {
        Self::next(&self.decisions, timeout).await
    }

    pub async fn next_rejection(&self, timeout: Duration) -> Option<Rejection> {
        Self::next(&self.rejections, timeout).await
    }

    /// Publishes `obs` and returns its action and decision record, skipping messages about
    /// other steps.
    pub async fn step(
        &self,
        obs: &Observation,
        timeout: Duration,
    ) -> Result<(ActionMsg, DecisionRecord), String> {
        let end = tokio::time::Instant::now() + timeout;
        self.publish(obs).await;
        let action = loop {
            let left = end.saturating_duration_since(tokio::time::Instant::now());
            match self.next_action(left).await {
                Some(a) if a.step == obs.step => break a,
                Some(_) => continue,
                None => {
                    return Err(format!(
                        "no action for step {} within {timeout:?}",
                        obs.step
                    ))
                }
            }
        };
        let record = loop {
            let left = end.saturating_duration_since(tokio::time::Instant::now());
            match self.next_decision(left).await {
                Some(d) if d.step == obs.step && d.action.is_some() => break d,
                Some(_) => continue,
                None => {
                    return Err(format!(
                        "no decision record for step {} within {timeout:?}",
                        obs.step
                    ))
                }
            }
        };
        Ok((action, record))
    }

    /// Steps until one answers, for the first step after start-up when subscriptions may still
    /// be propagating; gives up after `timeout`.
    pub async fn first_step(&self, first: u64, timeout: Duration) -> u64 {
        let end = Instant::now() + timeout;
        let mut step = first;
        while Instant::now() < end {
            let obs = test_observation(&self.id, step, 64, 48);
            if self.step(&obs, Duration::from_millis(1500)).await.is_ok() {
                return step + 1;
            }
            step += 1;
        }
        panic!("the fabric answered no step within {timeout:?}");
    }
}

/// The processes of one fabric, started against one router.
pub struct Fabric {
    pub router: Router,
    pub coordinator: Option<Spawned>,
    pub samplers: Vec<Spawned>,
    pub replicas: Vec<Spawned>,
}

/// Start-up wait for any process.
pub const START_TIMEOUT: Duration = Duration::from_secs(30);

impl Fabric {
    pub async fn new() -> Fabric {
        Fabric {
            router: Router::start().await,
            coordinator: None,
            samplers: vec![],
            replicas: vec![],
        }
    }

    fn args(&self, http: SocketAddr, extra: &[String]) -> Vec<String> {
        let mut args = self.router.overrides();
        args.push("--set".into());
        args.push(format!(r#"http_addr="{http}""#));
        args.extend_from_slice(extra);
        args
    }

    /// Starts the real coordinator with `--set` overrides such as `k=8`.
    pub async fn start_coordinator(&mut self, sets: &[&str]) {
        let http = free_http_addr();
        let mut extra = vec![];
        for s in sets {
            extra.push("--set".to_string());
            extra.push(s.to_string());
        }
        let args = self.args(http, &extra);
        self.coordinator = Some(Spawned::start(
            "coordinator",
            &workspace_bin("verispace-coordinator"),
            &args,
            http,
        ));
    }

    /// Starts the sampler test double (the real sampler serving [`crate::doubles::ScriptedPolicy`]).
    pub async fn start_test_sampler(&mut self, id: &str, cost_ms: f64) {
        let http = free_http_addr();
        let mut args = self.args(http, &["--set".into(), format!(r#"id="{id}""#)]);
        args.extend(["--cost-ms".to_string(), cost_ms.to_string()]);
        let mut p = Spawned::start(id, &workspace_bin("test-sampler"), &args, http);
        wait_ready(&mut p, START_TIMEOUT).await;
        self.samplers.push(p);
    }

    /// Starts a replica serving [`crate::doubles::ReferenceScorer`].
    pub async fn start_test_replica(&mut self, id: &str, scene_ms: f64, per_candidate_ms: f64) {
        let http = free_http_addr();
        let mut args = self.args(http, &["--set".into(), format!(r#"id="{id}""#)]);
        args.extend([
            "--scene-ms".to_string(),
            scene_ms.to_string(),
            "--per-candidate-ms".to_string(),
            per_candidate_ms.to_string(),
        ]);
        let mut p = Spawned::start(id, &workspace_bin("test-verifier"), &args, http);
        wait_ready(&mut p, START_TIMEOUT).await;
        self.replicas.push(p);
    }

    /// Starts the product `verispace-verifier` binary with `--set` overrides (e.g. its
    /// checkpoint).
    pub async fn start_verifier(&mut self, id: &str, sets: &[String]) {
        let http = free_http_addr();
        let mut args = self.args(http, &["--set".into(), format!(r#"id="{id}""#)]);
        for s in sets {
            args.push("--set".into());
            args.push(s.clone());
        }
        let mut p = Spawned::start(id, &workspace_bin("verispace-verifier"), &args, http);
        wait_ready(&mut p, START_TIMEOUT).await;
        self.replicas.push(p);
    }

    /// Starts the product `verispace-sampler` binary with `--set` overrides (e.g. its policy
    /// backend).
    pub async fn start_sampler(&mut self, id: &str, sets: &[String]) {
        let http = free_http_addr();
        let mut args = self.args(http, &["--set".into(), format!(r#"id="{id}""#)]);
        for s in sets {
            args.push("--set".into());
            args.push(s.clone());
        }
        let mut p = Spawned::start(id, &workspace_bin("verispace-sampler"), &args, http);
        wait_ready(&mut p, START_TIMEOUT).await;
        self.samplers.push(p);
    }

    /// Waits until the coordinator is ready (a sampler and a replica are live).
    pub async fn wait_coordinator(&mut self) {
        wait_ready(
            self.coordinator.as_mut().expect("coordinator started"),
            START_TIMEOUT,
        )
        .await;
    }

    pub fn coordinator(&self) -> &Spawned {
        self.coordinator.as_ref().expect("coordinator started")
    }

    /// Polls the coordinator's metrics until `name` reaches `value` or `timeout` passes.
    pub async fn wait_metric(
        &self,
        name: &str,
        labels: &[(&str, &str)],
        value: f64,
        timeout: Duration,
    ) -> f64 {
        let end = Instant::now() + timeout;
        let mut last = f64::NAN;
        while Instant::now() < end {
            last = metric(&scrape(self.coordinator()).await, name, labels).unwrap_or(f64::NAN);
            if last == value {
                return last;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("{name}{labels:?} is {last}, expected {value} within {timeout:?}");
    }
}
