//! The coordinator process: runs every robot's control steps.
//!
//! Per observation: ask a sampler for `k` candidates, split them across the live verifier
//! replicas ([`dispatch`]), choose from the scores by the configured selection rule, and
//! publish the action and the decision record to the robot. It serves any number of robots
//! at once, one step at a time per robot; an observation that a newer one replaces before its
//! step starts is dropped, counted and reported, never queued. It also keeps the last few raw
//! observations of each robot under `keys::stored_observation`, for replicas and samplers
//! that missed a publication.

pub mod dispatch;
pub mod membership;
pub mod metrics;

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::future::{BoxFuture, FutureExt};
use prometheus::Registry;
use serde::{Deserialize, Serialize};
use tokio::sync::Notify;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, QueryTarget};

use verispace_common::internal::{
    self, ErrorReply, SampleReply, SampleRequest, ScoreReply, ScoreRequest,
};
use verispace_common::net::ZenohSettings;
use verispace_common::protocol::{
    self, ActionMsg, DecisionRecord, Rejection, StageTimings, StepFlags, PROTOCOL_VERSION,
};
use verispace_common::selection::{Selection, Selector};
use verispace_common::{keys, telemetry, validate, Action, Limits, Observation};

use dispatch::{AttemptError, DispatchPolicy, ScoreTransport};
use membership::LiveSet;
use metrics::Metrics;

/// What to send when no candidate could be scored in time.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fallback {
    /// Zero motion, gripper kept at its observed opening.
    Hold,
    /// The sampler's first candidate, unverified (a hold when there is none).
    FirstCandidate,
}

impl Fallback {
    fn label(self) -> &'static str {
        match self {
            Fallback::Hold => "hold",
            Fallback::FirstCandidate => "first-candidate",
        }
    }
}

/// The coordinator's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// How to join the zenoh network.
    pub zenoh: ZenohSettings,
    /// Address of the `/metrics`, `/health` and `/ready` endpoints.
    pub http_addr: SocketAddr,
    /// Input limits; `k` must lie within `limits.min_k..=limits.max_k`.
    pub limits: Limits,
    /// Candidates sampled and scored per step.
    pub k: u32,
    /// Sampling temperature.
    pub temperature: f32,
    /// Time from an observation's arrival to its action's publication, in ms. Whatever is
    /// not scored by then is left out; with nothing scored, the fallback is sent.
    pub step_deadline_ms: u64,
    /// Time allowed for the sampler, in ms (bounded by the step deadline).
    pub sample_timeout_ms: u64,
    /// Candidates per replica request; 0 splits them evenly across the live replicas.
    pub subset_size: u32,
    /// Fraction of the remaining deadline one replica request may use, so that a subset
    /// whose replica fails or hangs can be re-dispatched to another in the time left.
    pub replica_share: f32,
    /// No re-dispatch is started with less than this left before the deadline, in ms.
    pub min_attempt_ms: u64,
    /// What to send when nothing was scored in time.
    pub fallback: Fallback,
    /// Send each live replica its share of the step's candidates when the step starts, as an
    /// index range of the set the sampler publishes, so the candidates reach the replicas in
    /// one hop from the sampler instead of two through the coordinator. A share whose replica
    /// fails is re-dispatched with the candidates themselves, as without it. When the sampler
    /// returns fewer than `k`, each share covers what of its range the set has.
    pub early_shares: bool,
    /// How the scores choose the action: `argmax` (the paper's rule), `gripper-majority` (the
    /// highest score among the candidates that give the gripper command most candidates give)
    /// or `consensus` (the score standardised over the step's candidates, less each
    /// candidate's standardised summed distance to the others, so that the samples' agreement
    /// counts as much as the verifier; needs `action_ranges`). The default is the paper's;
    /// `deploy/coordinator.toml` and the demo use `consensus`, which measured best with the
    /// served verifiers.
    pub selection: Selection,
    /// The base policy's range of each action dimension (its q99 - q01; 1 for the gripper),
    /// which the `consensus` rule divides each dimension's difference by;
    /// `deploy/coordinator.toml` gives the shipped policy's. The other rules do not use them,
    /// but given ones must still be finite and positive.
    pub action_ranges: Option<[f32; 7]>,
    /// Raw observations kept per robot for replicas and samplers that missed them.
    pub store_steps: usize,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            zenoh: ZenohSettings::default(),
            http_addr: "127.0.0.1:9100".parse().expect("literal address"),
            limits: Limits::default(),
            k: 8,
            temperature: 1.0,
            step_deadline_ms: 1000,
            sample_timeout_ms: 700,
            subset_size: 0,
            replica_share: 0.5,
            min_attempt_ms: 5,
            fallback: Fallback::Hold,
            early_shares: true,
            selection: Selection::Argmax,
            action_ranges: None,
            store_steps: 8,
        }
    }
}

/// Why the coordinator could not run.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Net(#[from] verispace_common::net::NetError),
    #[error("zenoh: {0}")]
    Zenoh(#[from] zenoh::Error),
    #[error("metrics endpoint: {0}")]
    Http(#[from] std::io::Error),
}

impl Config {
    /// The selection rule with what it needs, or why the configuration does not give it.
    fn selector(&self) -> Result<Selector, CoordinatorError> {
        Selector::new(self.selection, self.action_ranges)
            .map_err(|e| CoordinatorError::Config(e.to_string()))
    }

    fn check(&self) -> Result<(), CoordinatorError> {
        let bad = |m: String| Err(CoordinatorError::Config(m));
        validate::check_k(self.k, &self.limits).or_else(|e| bad(e.to_string()))?;
        validate::check_temperature(self.temperature, &self.limits)
            .or_else(|e| bad(e.to_string()))?;
        if self.step_deadline_ms == 0 {
            return bad("step_deadline_ms must be positive".into());
        }
        if !(self.replica_share > 0.0 && self.replica_share <= 1.0) {
            return bad(format!(
                "replica_share is {}, expected a fraction in (0, 1]",
                self.replica_share
            ));
        }
        Ok(())
    }
}

/// An observation waiting for its step.
struct Arrival {
    obs: Arc<Observation>,
    arrived: Instant,
}

/// One robot's queue of length one.
#[derive(Default)]
struct Lane {
    /// The newest observation not yet taken by the robot's worker. A newer arrival replaces
    /// it (and reports it as superseded); nothing queues behind it.
    latest: Mutex<Option<Arrival>>,
    /// Wakes the worker; `notify_one` keeps a permit, so an arrival is never missed.
    wake: Notify,
    /// Set when an observation arrives while a step is in progress.
    newer_arrived: AtomicBool,
}

struct Shared {
    config: Config,
    selector: Selector,
    session: zenoh::Session,
    metrics: Arc<Metrics>,
    replicas: LiveSet,
    samplers: LiveSet,
    /// Raw observation bytes per robot, newest last, for `keys::stored_observation` queries.
    store: Mutex<HashMap<String, VecDeque<(u64, ZBytes)>>>,
    /// Round-robin position over samplers.
    next_sampler: AtomicUsize,
    /// The next candidate-set tag: random per coordinator, so that two coordinators' requests
    /// for the same step publish sets that replicas tell apart.
    next_tag: AtomicU64,
    queriers: Arc<Queriers>,
}

/// Runs the coordinator until `shutdown` is cancelled.
pub async fn run(config: Config, shutdown: CancellationToken) -> Result<(), CoordinatorError> {
    config.check()?;
    let selector = config.selector()?;
    let registry = Registry::new();
    let metrics = Arc::new(Metrics::new(&registry, config.fallback.label()));
    let session = config.zenoh.open().await?;
    let queriers = Arc::new(Queriers::new(
        session.clone(),
        Duration::from_millis(config.step_deadline_ms),
    ));
    let on_replica = {
        let (m, q) = (metrics.clone(), queriers.clone());
        move |id: &str, joined: bool| {
            if joined {
                m.replica_joined(id)
            } else {
                q.forget(&keys::score(id))
            }
        }
    };
    let on_sampler = {
        let q = queriers.clone();
        move |id: &str, joined: bool| {
            if !joined {
                q.forget(&keys::sampler(id))
            }
        }
    };
    let replicas = LiveSet::track(
        &session,
        keys::ALL_REPLICAS_ALIVE,
        metrics.live_replicas.clone(),
        on_replica,
        shutdown.clone(),
    )
    .await?;
    let samplers = LiveSet::track(
        &session,
        keys::ALL_SAMPLERS_ALIVE,
        metrics.live_samplers.clone(),
        on_sampler,
        shutdown.clone(),
    )
    .await?;
    let ready = {
        let (r, s) = (replicas.clone(), samplers.clone());
        Arc::new(move || !r.is_empty() && !s.is_empty())
    };
    // Subscribe before announcing readiness, so a robot that waits for `/ready` is heard.
    let observations = session.declare_subscriber(keys::ALL_OBSERVATIONS).await?;
    let (_addr, http) = telemetry::serve_http(
        config.http_addr,
        registry,
        ready,
        shutdown.clone().cancelled_owned(),
    )
    .await?;

    let shared = Arc::new(Shared {
        config,
        selector,
        session: session.clone(),
        metrics,
        replicas,
        samplers,
        store: Mutex::new(HashMap::new()),
        next_sampler: AtomicUsize::new(0),
        next_tag: AtomicU64::new(random_u64()),
        queriers,
    });
    let store_queryable = session
        .declare_queryable(keys::ALL_STORED_OBSERVATIONS)
        .await?;
    let store_task = {
        let shared = shared.clone();
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            loop {
                let query = tokio::select! {
                    _ = shutdown.cancelled() => return,
                    q = store_queryable.recv_async() => match q { Ok(q) => q, Err(_) => return },
                };
                let found = keys::parse_stored_observation(query.key_expr().as_str()).and_then(
                    |(robot, step)| {
                        let store = shared.store.lock().expect("store lock");
                        // The newest arrival of the step: a robot that restarted counts its
                        // steps again from 0, and its earlier run's may still be stored.
                        store
                            .get(robot)?
                            .iter()
                            .rev()
                            .find(|(s, _)| *s == step)
                            .map(|(_, b)| b.clone())
                    },
                );
                let sent = match found {
                    Some(bytes) => {
                        shared.metrics.observations_served.inc();
                        query
                            .reply(query.key_expr().clone(), bytes)
                            .express(true)
                            .await
                    }
                    None => {
                        let err = ErrorReply {
                            kind: "not_found".into(),
                            message: format!(
                                "{} is not in the coordinator's store",
                                query.key_expr()
                            ),
                        };
                        query.reply_err(internal::encode(&err)).await
                    }
                };
                if let Err(e) = sent {
                    tracing::warn!(error = %e, "could not answer a store query");
                }
            }
        })
    };

    tracing::info!(
        k = shared.config.k,
        deadline_ms = shared.config.step_deadline_ms,
        "coordinator running"
    );
    let mut lanes: HashMap<String, Arc<Lane>> = HashMap::new();
    loop {
        let sample = tokio::select! {
            _ = shutdown.cancelled() => break,
            s = observations.recv_async() => match s { Ok(s) => s, Err(_) => break },
        };
        let arrived = Instant::now();
        let Some(robot) = keys::robot_of(sample.key_expr().as_str()).map(str::to_string) else {
            continue;
        };
        let payload = sample.payload().clone();
        let bytes = payload.to_bytes();
        let obs = match validate::check_id("robot", &robot, &shared.config.limits)
            .and_then(|()| protocol::decode_observation(&bytes, &robot, &shared.config.limits))
        {
            Ok(obs) => obs,
            Err(e) => {
                shared
                    .metrics
                    .rejected
                    .with_label_values(&[e.reason()])
                    .inc();
                let step = protocol::peek_step(&bytes);
                tracing::warn!(%robot, ?step, error = %e, "observation refused");
                let rejection = protocol::encode(&Rejection::new(&robot, step, &e));
                // A robot id that cannot form a key cannot be answered.
                if validate::check_id("robot", &robot, &shared.config.limits).is_ok() {
                    if let Err(e) = session.put(keys::rejected(&robot), rejection).await {
                        tracing::warn!(error = %e, "could not publish a rejection");
                    }
                }
                continue;
            }
        };
        {
            let mut store = shared.store.lock().expect("store lock");
            let q = store.entry(robot.clone()).or_default();
            q.push_back((obs.step, payload));
            while q.len() > shared.config.store_steps.max(1) {
                q.pop_front();
            }
        }
        let lane = lanes.entry(robot.clone()).or_insert_with(|| {
            let lane = Arc::new(Lane::default());
            tokio::spawn(robot_worker(
                shared.clone(),
                robot.clone(),
                lane.clone(),
                shutdown.clone(),
            ));
            lane
        });
        let replaced = lane.latest.lock().expect("lane lock").replace(Arrival {
            obs: Arc::new(obs),
            arrived,
        });
        lane.newer_arrived.store(true, Ordering::Relaxed);
        lane.wake.notify_one();
        if let Some(old) = replaced {
            shared.metrics.superseded.inc();
            tracing::info!(%robot, step = old.obs.step, "observation superseded before its step started");
            let record = DecisionRecord {
                v: PROTOCOL_VERSION,
                robot: robot.clone(),
                step: old.obs.step,
                candidates: vec![],
                scores: vec![],
                scored_by: vec![],
                reasoning: vec![],
                chosen: None,
                action: None,
                timings: StageTimings::default(),
                flags: StepFlags {
                    superseded: true,
                    ..Default::default()
                },
                note: Some("a newer observation arrived before this one's step started".into()),
            };
            if let Err(e) = session
                .put(keys::decision(&robot), protocol::encode(&record))
                .await
            {
                tracing::warn!(error = %e, "could not publish a decision record");
            }
        }
    }
    store_task.abort();
    let _ = session.close().await;
    let _ = http.await;
    Ok(())
}

async fn robot_worker(
    shared: Arc<Shared>,
    robot: String,
    lane: Arc<Lane>,
    shutdown: CancellationToken,
) {
    let publish = |key: String| {
        let session = shared.session.clone();
        async move {
            session
                .declare_publisher(key)
                .congestion_control(CongestionControl::Block)
                .express(true)
                .await
        }
    };
    let (action_pub, decision_pub) = match (
        publish(keys::action(&robot)).await,
        publish(keys::decision(&robot)).await,
    ) {
        (Ok(a), Ok(d)) => (a, d),
        (Err(e), _) | (_, Err(e)) => {
            tracing::error!(%robot, error = %e, "cannot declare the robot's publishers");
            return;
        }
    };
    loop {
        let next = lane.latest.lock().expect("lane lock").take();
        let Some(arrival) = next else {
            tokio::select! {
                _ = shutdown.cancelled() => return,
                _ = lane.wake.notified() => continue,
            }
        };
        lane.newer_arrived.store(false, Ordering::Relaxed);
        let span = tracing::info_span!("step", robot = %robot, step = arrival.obs.step);
        let (action, mut record) = run_step(&shared, &arrival).instrument(span.clone()).await;
        record.flags.superseded = lane.newer_arrived.load(Ordering::Relaxed);
        let t_pub = Instant::now();
        let msg = ActionMsg {
            v: PROTOCOL_VERSION,
            robot: robot.clone(),
            step: arrival.obs.step,
            action: action.0,
            verified: record.chosen.is_some()
                && !record.flags.fallback
                && !record.flags.skipped_verification,
            flags: record.flags,
        };
        if let Err(e) = action_pub.put(protocol::encode(&msg)).await {
            span.in_scope(|| tracing::error!(error = %e, "could not publish the action"));
        }
        let publish_time = t_pub.elapsed();
        span.in_scope(
            || tracing::debug!(chosen = ?record.chosen, flags = ?record.flags, "action published"),
        );
        let total = arrival.arrived.elapsed();
        record.timings.publish_ms = ms(publish_time);
        record.timings.total_ms = ms(total);
        shared
            .metrics
            .stage
            .with_label_values(&["publish"])
            .observe(publish_time.as_secs_f64());
        shared.metrics.step.observe(total.as_secs_f64());
        if let Err(e) = decision_pub.put(protocol::encode(&record)).await {
            span.in_scope(|| tracing::warn!(error = %e, "could not publish the decision record"));
        }
    }
}

fn ms(d: Duration) -> f32 {
    d.as_secs_f32() * 1e3
}

/// One step up to the choice of action; the caller publishes.
async fn run_step(shared: &Shared, arrival: &Arrival) -> (Action, DecisionRecord) {
    let config = &shared.config;
    let obs = &arrival.obs;
    let deadline = arrival.arrived + Duration::from_millis(config.step_deadline_ms);
    let mut record = DecisionRecord {
        v: PROTOCOL_VERSION,
        robot: obs.robot.clone(),
        step: obs.step,
        candidates: vec![],
        scores: vec![],
        scored_by: vec![],
        reasoning: vec![],
        chosen: None,
        action: None,
        timings: StageTimings::default(),
        flags: StepFlags::default(),
        note: None,
    };

    let t0 = Instant::now();
    tracing::debug!("step started");
    // The replicas of this step, and how its candidates will be split among them, are fixed
    // now, so the shares can be sent while the sampler samples.
    let replicas = shared.replicas.snapshot();
    let transport = ZenohTransport {
        queriers: shared.queriers.clone(),
    };
    let policy = DispatchPolicy {
        subset_size: config.subset_size as usize,
        replica_share: config.replica_share,
        min_attempt: Duration::from_millis(config.min_attempt_ms),
    };
    let rotation = obs.step as usize;
    let tag = shared.next_tag.fetch_add(1, Ordering::Relaxed);
    let early = (config.early_shares && !replicas.is_empty()).then(|| {
        dispatch::send_shares(
            &transport,
            &replicas,
            &obs.robot,
            obs.step,
            config.k as usize,
            tag,
            deadline,
            rotation,
            policy,
        )
    });
    let sampled = sample(shared, obs, deadline, early.is_some().then_some(tag)).await;
    let sample_time = t0.elapsed();
    record.timings.sample_ms = ms(sample_time);
    shared
        .metrics
        .stage
        .with_label_values(&["sample"])
        .observe(sample_time.as_secs_f64());
    let (candidates, skip) = match sampled {
        Ok(reply) => (reply.candidates, reply.skip_verification),
        Err(message) => {
            shared.metrics.sampler_errors.inc();
            tracing::warn!(%message, "sampling failed");
            record.note = Some(format!("sampling failed: {message}"));
            (vec![], false)
        }
    };
    let k = candidates.len();
    record.candidates = candidates.iter().map(|a| a.0).collect();
    record.scores = vec![None; k];
    record.scored_by = vec![None; k];
    record.reasoning = vec![None; k];

    let count_early = |used: bool| {
        let outcome = if used { "used" } else { "dropped" };
        shared
            .metrics
            .early_shares
            .with_label_values(&[outcome])
            .inc();
    };
    if early.is_some() && (skip || k == 0) {
        count_early(false);
    }
    if skip && k > 0 {
        shared.metrics.steps.with_label_values(&["skipped"]).inc();
        record.flags.skipped_verification = true;
        record.chosen = Some(0);
        record.action = Some(candidates[0].0);
        return (candidates[0], record);
    }

    let t1 = Instant::now();
    if k > 0 {
        if replicas.is_empty() {
            record.note = Some("no live verifier replica".into());
        }
        let live = {
            let set = shared.replicas.clone();
            move || set.snapshot()
        };
        tracing::debug!(k, replicas = replicas.len(), "candidates received");
        let sent_early = early.is_some();
        let v = dispatch::verify(
            &transport,
            &replicas,
            &live,
            &obs.robot,
            obs.step,
            &candidates,
            deadline,
            rotation,
            policy,
            early,
        )
        .await;
        if sent_early {
            count_early(v.early_shares_used);
        }
        for a in &v.attempts {
            let m = &shared.metrics;
            match &a.result {
                Ok(()) => m
                    .replica_latency
                    .with_label_values(&[&a.replica])
                    .observe(a.elapsed.as_secs_f64()),
                Err(AttemptError::Timeout) => {
                    m.replica_timeouts.with_label_values(&[&a.replica]).inc()
                }
                Err(AttemptError::Failed(_)) => {
                    m.replica_errors.with_label_values(&[&a.replica]).inc()
                }
            }
            if a.redispatch {
                m.redispatches.inc();
            }
        }
        shared.metrics.candidates_scored.inc_by(v.scored() as u64);
        record.scores = v.scores;
        record.scored_by = v.scored_by;
        record.reasoning = v.reasoning;
    }
    let verify_time = t1.elapsed();
    record.timings.verify_ms = ms(verify_time);
    shared
        .metrics
        .stage
        .with_label_values(&["verify"])
        .observe(verify_time.as_secs_f64());

    let t2 = Instant::now();
    let best = shared.selector.select(&candidates, &record.scores);
    let action = match best {
        Some(i) => {
            let scored = record.scores.iter().filter(|s| s.is_some()).count();
            if scored < k {
                record.flags.degraded = true;
                record.note.get_or_insert_with(|| {
                    format!("{scored} of {k} candidates scored before the deadline")
                });
                shared.metrics.steps.with_label_values(&["degraded"]).inc();
            } else {
                shared.metrics.steps.with_label_values(&["verified"]).inc();
            }
            record.chosen = Some(i as u32);
            candidates[i]
        }
        None => {
            record.flags.fallback = true;
            shared
                .metrics
                .fallbacks
                .with_label_values(&[config.fallback.label()])
                .inc();
            shared.metrics.steps.with_label_values(&["fallback"]).inc();
            record
                .note
                .get_or_insert_with(|| "no candidate was scored before the deadline".into());
            match (config.fallback, candidates.first()) {
                (Fallback::FirstCandidate, Some(first)) => {
                    record.chosen = Some(0);
                    *first
                }
                _ => Action::hold(obs.state.gripper),
            }
        }
    };
    record.action = Some(action.0);
    let select_time = t2.elapsed();
    record.timings.select_ms = ms(select_time);
    shared
        .metrics
        .stage
        .with_label_values(&["select"])
        .observe(select_time.as_secs_f64());
    (action, record)
}

/// Asks a live sampler (round-robin) for candidates, to be published under `publish_tag` too
/// when it is set.
async fn sample(
    shared: &Shared,
    obs: &Observation,
    deadline: Instant,
    publish_tag: Option<u64>,
) -> Result<SampleReply, String> {
    let config = &shared.config;
    let samplers = shared.samplers.snapshot();
    if samplers.is_empty() {
        return Err("no live sampler".into());
    }
    let sampler = &samplers[shared.next_sampler.fetch_add(1, Ordering::Relaxed) % samplers.len()];
    let timeout = Duration::from_millis(config.sample_timeout_ms)
        .min(deadline.saturating_duration_since(Instant::now()));
    let request = SampleRequest {
        robot: obs.robot.clone(),
        step: obs.step,
        k: config.k,
        temperature: config.temperature,
        publish_tag,
    };
    let reply: SampleReply = query(
        &shared.queriers,
        keys::sampler(sampler),
        internal::encode(&request),
        timeout,
    )
    .await
    .map_err(|e| format!("sampler {sampler}: {e:?}"))?;
    if reply.candidates.len() > config.k as usize {
        return Err(format!(
            "sampler {sampler} returned {} candidates for k = {}",
            reply.candidates.len(),
            config.k
        ));
    }
    if let Some(i) = reply.candidates.iter().position(|a| !a.is_finite()) {
        return Err(format!(
            "sampler {sampler} returned a non-finite candidate {i}"
        ));
    }
    Ok(reply)
}

/// One get to one queryable, first reply only, decoded as `T`. The query leaves before this
/// returns; the future only waits for the reply.
///
/// The reply is decoded in zenoh's callback, on its receiving thread, and handed to the
/// waiting task through a oneshot: a reply channel read by a task of its own would cost one
/// more thread wake-up between a replica's last score and the step's argmax.
fn query<T: serde::de::DeserializeOwned + Send + 'static>(
    queriers: &Queriers,
    key: String,
    payload: Vec<u8>,
    timeout: Duration,
) -> BoxFuture<'static, Result<T, AttemptError>> {
    use zenoh::Wait;
    let (tx, rx) = tokio::sync::oneshot::channel();
    let tx = Mutex::new(Some(tx));
    let sent = queriers.get(key).and_then(|querier| {
        querier
            .get()
            .payload(payload)
            .callback(move |reply| {
                let first = tx.lock().expect("reply lock").take();
                if let Some(tx) = first {
                    let _ = tx.send(decode_reply::<T>(&reply));
                }
            })
            .wait()
    });
    async move {
        sent.map_err(|e| AttemptError::Failed(e.to_string()))?;
        match tokio::time::timeout(timeout, rx).await {
            Ok(Ok(reply)) => reply,
            // zenoh dropped the callback without a reply: the query finished unanswered.
            Ok(Err(_)) => Err(AttemptError::Failed("no reply (gone?)".into())),
            Err(_) => Err(AttemptError::Timeout),
        }
    }
    .boxed()
}

/// A reply's payload decoded as `T`, or the error it carries.
fn decode_reply<T: serde::de::DeserializeOwned>(
    reply: &zenoh::query::Reply,
) -> Result<T, AttemptError> {
    match reply.result() {
        Ok(sample) => internal::decode::<T>(&sample.payload().to_bytes())
            .map_err(|e| AttemptError::Failed(format!("unreadable reply: {e}"))),
        Err(err) => {
            let bytes = err.payload().to_bytes();
            match internal::decode::<ErrorReply>(&bytes) {
                Ok(e) => Err(AttemptError::Failed(format!("{}: {}", e.kind, e.message))),
                // zenoh's own error replies (a query timeout) are plain text.
                Err(_) => {
                    let text = String::from_utf8_lossy(&bytes);
                    if text.to_ascii_lowercase().contains("timeout") {
                        Err(AttemptError::Timeout)
                    } else {
                        Err(AttemptError::Failed(text.into_owned()))
                    }
                }
            }
        }
    }
}

/// Declared queriers, one per key, so a query does not resolve its routes anew each time.
pub(crate) struct Queriers {
    session: zenoh::Session,
    /// The longest any query may wait for zenoh's own timeout; attempts are cut shorter.
    timeout: Duration,
    declared: Mutex<HashMap<String, Arc<zenoh::query::Querier<'static>>>>,
}

impl Queriers {
    fn new(session: zenoh::Session, timeout: Duration) -> Self {
        Queriers {
            session,
            timeout,
            declared: Default::default(),
        }
    }

    /// The querier of `key`, declared on first use. Declaring is synchronous in zenoh (its
    /// `.await` only wraps `wait`), so a query can leave without an async context.
    fn get(&self, key: String) -> zenoh::Result<Arc<zenoh::query::Querier<'static>>> {
        use zenoh::Wait;
        if let Some(q) = self.declared.lock().expect("querier lock").get(&key) {
            return Ok(q.clone());
        }
        // Declared outside the lock; if two steps race, the second declaration is dropped.
        let querier = Arc::new(
            self.session
                .declare_querier(key.clone())
                .target(QueryTarget::BestMatching)
                .consolidation(ConsolidationMode::None)
                .express(true)
                .timeout(self.timeout)
                .wait()?,
        );
        Ok(self
            .declared
            .lock()
            .expect("querier lock")
            .entry(key)
            .or_insert(querier)
            .clone())
    }

    /// Forgets the querier of a key whose queryable left.
    fn forget(&self, key: &str) {
        self.declared.lock().expect("querier lock").remove(key);
    }
}

struct ZenohTransport {
    queriers: Arc<Queriers>,
}

impl ScoreTransport for ZenohTransport {
    fn score(
        &self,
        replica: &str,
        request: ScoreRequest,
        timeout: Duration,
    ) -> BoxFuture<'static, Result<ScoreReply, AttemptError>> {
        query::<ScoreReply>(
            &self.queriers,
            keys::score(replica),
            internal::encode(&request),
            timeout,
        )
    }
}

/// A random number from the standard library's per-process hash keys, enough to keep two
/// coordinators' tags apart.
fn random_u64() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.finish()
}
