//! The verifier replica process: scores subsets of a step's candidates over zenoh.
//!
//! One replica per process, several per host if wanted, each with its own id. A replica
//! declares the liveliness token `keys::replica_alive(id)` (how the coordinator discovers it)
//! and the queryable `keys::score(id)`. It subscribes to every robot's observations and starts
//! encoding the scene the moment one arrives, so a score request, which carries only the robot,
//! the step and the candidates, leaves only candidate-dependent work on the critical path. A
//! request sent when the step starts names its share of the candidates the sampler is about to
//! publish instead of carrying them; the replica takes them from that publication
//! ([`published`]), so they reach it in one hop.
//!
//! The serving code is generic over a [`Scorer`] and knows nothing of layers.

pub mod model;
mod published;
pub mod scorer;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::FutureExt;
use prometheus::{Histogram, HistogramOpts, IntCounter, IntCounterVec, Opts, Registry};
use published::PublishedSets;
use serde::{Deserialize, Serialize};
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use verispace_common::internal::{self, CandidateSet, ErrorReply, ScoreReply, ScoreRequest};
use verispace_common::net::{Responder, ZenohSettings};
use verispace_common::observation_cache::{ObservationCache, Patience};
use verispace_common::{keys, telemetry, validate, Action, InputError, Limits, Observation};

pub use scorer::{Scored, Scorer, ScorerError};

/// The device named by `Config::device`.
pub fn device(name: &str) -> Result<candle_core::Device, ScorerError> {
    match name {
        "cpu" => Ok(candle_core::Device::Cpu),
        cuda if cuda == "cuda" || cuda.starts_with("cuda:") => {
            let ordinal = cuda
                .strip_prefix("cuda:")
                .map(|n| n.parse::<usize>())
                .transpose();
            let ordinal = ordinal
                .map_err(|_| ScorerError::Load(format!("device {cuda:?}: expected cuda:N")))?;
            candle_core::Device::new_cuda(ordinal.unwrap_or(0)).map_err(|e| {
                ScorerError::Load(format!("device {cuda:?}: {e} (build with --features cuda)"))
            })
        }
        other => Err(ScorerError::Load(format!(
            "device {other:?}: expected cpu, cuda or cuda:N"
        ))),
    }
}

/// Loads the configured checkpoint onto the configured device.
pub fn load_checkpoint(config: &Config) -> Result<model::verispace::VeriSpace, ScorerError> {
    let dir = config
        .checkpoint
        .as_ref()
        .ok_or_else(|| ScorerError::Load("no checkpoint configured (set `checkpoint`)".into()))?;
    let device = device(&config.device)?;
    model::checkpoint::load(dir, &device).map_err(|e| ScorerError::Load(e.to_string()))
}

/// The replica's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// This replica's id, unique in the deployment; part of its key expressions.
    pub id: String,
    /// How to join the zenoh network.
    pub zenoh: ZenohSettings,
    /// Address of the `/metrics`, `/health` and `/ready` endpoints.
    pub http_addr: SocketAddr,
    /// Input limits; `limits.max_k` also bounds the candidates of one request.
    pub limits: Limits,
    /// Observations (encoded scenes) kept per robot.
    pub cache_steps: usize,
    /// How long a request waits for the robot's publication before fetching it, in ms.
    pub arrival_grace_ms: u64,
    /// Time allowed to fetch an observation from the coordinator's store, in ms.
    pub fetch_timeout_ms: u64,
    /// The longest a request for a share of candidates not yet published waits for the
    /// sampler's publication, in ms, whatever the request asks.
    pub max_share_wait_ms: u64,
    /// Model computations (scene encodings and scorings) run at once. One suits a GPU or a
    /// model that uses every core; raise it for light models on many cores.
    pub max_concurrent_compute: usize,
    /// The checkpoint directory the `verispace-verifier` binary serves (`config.json`,
    /// `model.safetensors`, `tokenizer.json`).
    pub checkpoint: Option<std::path::PathBuf>,
    /// `cpu`, or `cuda` / `cuda:N` in builds with the `cuda` feature.
    pub device: String,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            id: "verifier-0".into(),
            zenoh: ZenohSettings::default(),
            http_addr: "127.0.0.1:9102".parse().expect("literal address"),
            limits: Limits::default(),
            cache_steps: 4,
            arrival_grace_ms: 50,
            fetch_timeout_ms: 500,
            max_share_wait_ms: 5000,
            max_concurrent_compute: 1,
            checkpoint: None,
            device: "cpu".into(),
        }
    }
}

/// Why the replica could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplicaError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Scorer(#[from] ScorerError),
    #[error(transparent)]
    Net(#[from] verispace_common::net::NetError),
    #[error("zenoh: {0}")]
    Zenoh(#[from] zenoh::Error),
    #[error("metrics endpoint: {0}")]
    Http(#[from] std::io::Error),
}

struct Metrics {
    requests: IntCounterVec,
    scene: Histogram,
    score: Histogram,
    scene_wait: Histogram,
    share_wait: Histogram,
    candidates: IntCounter,
    fetched: IntCounter,
    rejected: IntCounterVec,
}

impl Metrics {
    fn new(registry: &Registry) -> Self {
        let hist = |name: &str, help: &str| {
            let h = Histogram::with_opts(
                HistogramOpts::new(name, help).buckets(telemetry::LATENCY_BUCKETS.to_vec()),
            )
            .expect("metric");
            registry.register(Box::new(h.clone())).expect("register");
            h
        };
        let counter = |name: &str, help: &str| {
            let c = IntCounter::new(name, help).expect("metric");
            registry.register(Box::new(c.clone())).expect("register");
            c
        };
        let counter_vec = |name: &str, help: &str, label: &str| {
            let c = IntCounterVec::new(Opts::new(name, help), &[label]).expect("metric");
            registry.register(Box::new(c.clone())).expect("register");
            c
        };
        let m = Metrics {
            requests: counter_vec(
                "verispace_verifier_requests_total",
                "Score requests by outcome (ok, rejected, unavailable, skipped: nothing to score, as the sampler skipped verification or published fewer candidates than the share starts at, model_error).",
                "outcome",
            ),
            scene: hist(
                "verispace_verifier_scene_duration_seconds",
                "Time to encode one observation's scene.",
            ),
            score: hist(
                "verispace_verifier_score_duration_seconds",
                "Time to score one request's candidates.",
            ),
            scene_wait: hist(
                "verispace_verifier_scene_wait_seconds",
                "Time a score request waited for its scene (zero when the scene was ready).",
            ),
            share_wait: hist(
                "verispace_verifier_share_wait_seconds",
                "Time a request for a share of published candidates waited for the sampler's set.",
            ),
            candidates: counter(
                "verispace_verifier_candidates_scored_total",
                "Candidates scored by this replica.",
            ),
            fetched: counter(
                "verispace_verifier_observations_fetched_total",
                "Observations fetched from the coordinator because their publication was missed.",
            ),
            rejected: telemetry::rejected_inputs(registry),
        };
        for outcome in ["ok", "rejected", "unavailable", "skipped", "model_error"] {
            m.requests.with_label_values(&[outcome]);
        }
        m
    }
}

/// Loads a scorer with `load` (on a blocking thread, while `/health` already answers), then
/// serves it until `shutdown` is cancelled. `/ready` turns 200 once the scorer is loaded.
pub async fn run<S, L>(
    config: Config,
    load: L,
    shutdown: CancellationToken,
) -> Result<(), ReplicaError>
where
    S: Scorer,
    L: FnOnce() -> Result<S, ScorerError> + Send + 'static,
{
    validate::check_id("id", &config.id, &config.limits)
        .map_err(|e| ReplicaError::Config(e.to_string()))?;
    let registry = Registry::new();
    let metrics = Arc::new(Metrics::new(&registry));
    let ready = Arc::new(AtomicBool::new(false));
    let probe = ready.clone();
    let (_addr, http) = telemetry::serve_http(
        config.http_addr,
        registry,
        Arc::new(move || probe.load(Ordering::Relaxed)),
        shutdown.clone().cancelled_owned(),
    )
    .await?;

    let t0 = Instant::now();
    let scorer = tokio::select! {
        _ = shutdown.cancelled() => return Ok(()),
        s = tokio::task::spawn_blocking(load) => Arc::new(s.map_err(|e| ScorerError::Load(e.to_string()))??),
    };
    tracing::info!(id = %config.id, load_s = t0.elapsed().as_secs_f32(), "verifier loaded");

    let session = config.zenoh.open().await?;
    let compute = Arc::new(Semaphore::new(config.max_concurrent_compute.max(1)));
    let prepare = {
        let (scorer, compute, metrics) = (scorer.clone(), compute.clone(), metrics.clone());
        Arc::new(move |obs: Arc<Observation>| {
            let (scorer, compute, metrics) = (scorer.clone(), compute.clone(), metrics.clone());
            async move {
                let _permit = compute.acquire_owned().await.map_err(|e| e.to_string())?;
                let t = Instant::now();
                let scene = tokio::task::spawn_blocking(move || scorer.encode_scene(&obs))
                    .await
                    .map_err(|e| e.to_string())?
                    .map_err(|e| e.to_string())?;
                metrics.scene.observe(t.elapsed().as_secs_f64());
                Ok(Arc::new(scene))
            }
            .boxed()
        })
    };
    let cache: Arc<ObservationCache<S::Scene>> =
        ObservationCache::new(config.cache_steps, config.limits.clone(), prepare);
    let feed = cache
        .clone()
        .start_feed(&session, metrics.rejected.clone(), shutdown.clone())
        .await?;
    let published = PublishedSets::new();
    let shutting_down = published.clone();
    // Candidate sets are small and decoding one takes microseconds, so it happens in zenoh's
    // callback: the share waiting for the set is woken straight from zenoh's receiving thread,
    // without a channel and a task between them.
    let _sets = {
        let (sets, m, limits) = (published.clone(), metrics.clone(), config.limits.clone());
        session
            .declare_subscriber(keys::ALL_CANDIDATES)
            .callback(move |sample| {
                match read_candidate_set(&sample.payload().to_bytes(), &limits) {
                    Ok(set) => sets.insert(set),
                    Err(e) => {
                        m.rejected.with_label_values(&[e.reason()]).inc();
                        tracing::warn!(key = %sample.key_expr(), error = %e, "candidate set refused");
                    }
                }
            })
            .await?
    };
    let id = config.id.clone();
    let ctx = Arc::new(Ctx {
        patience: Patience {
            arrival_grace: Duration::from_millis(config.arrival_grace_ms),
            fetch_timeout: Duration::from_millis(config.fetch_timeout_ms),
        },
        config,
        scorer,
        cache,
        published,
        compute,
        metrics,
        session: session.clone(),
    });
    // Declared before the liveliness token, so a coordinator that sees the replica alive finds
    // it answering.
    let _queryable = verispace_common::net::answer_internal_queries(
        &session,
        &keys::score(&id),
        "score",
        move |bytes, responder| ctx.clone().answer(bytes, responder),
    )
    .await?;
    let _token = session
        .liveliness()
        .declare_token(keys::replica_alive(&id))
        .await?;
    ready.store(true, Ordering::Relaxed);
    tracing::info!(id = %id, "replica ready");

    shutdown.cancelled().await;
    feed.abort();
    shutting_down.close();
    let _ = session.close().await;
    let _ = http.await;
    Ok(())
}

struct Ctx<S: Scorer> {
    config: Config,
    patience: Patience,
    scorer: Arc<S>,
    cache: Arc<ObservationCache<S::Scene>>,
    published: Arc<PublishedSets>,
    compute: Arc<Semaphore>,
    metrics: Arc<Metrics>,
    session: zenoh::Session,
}

impl<S: Scorer> Ctx<S> {
    fn reject(&self, e: InputError) -> ErrorReply {
        self.metrics.rejected.with_label_values(&[e.reason()]).inc();
        self.metrics.requests.with_label_values(&["rejected"]).inc();
        ErrorReply {
            kind: e.reason().into(),
            message: e.to_string(),
        }
    }

    /// The candidates `req` asks to score: its own, or its share of the set the sampler
    /// publishes, waiting for it until the request's `wait_ms` (at most `max_share_wait_ms`)
    /// after `received`. Blocks while it waits.
    fn share_of(&self, req: &ScoreRequest, received: Instant) -> Result<Vec<Action>, ErrorReply> {
        let Some(share) = req.published else {
            return Ok(req.candidates.iter().map(|c| c.action).collect());
        };
        let t = Instant::now();
        let wait = Duration::from_millis((share.wait_ms as u64).min(self.config.max_share_wait_ms));
        let set = self
            .published
            .wait_blocking(&req.robot, req.step, share.tag, received + wait);
        self.metrics.share_wait.observe(t.elapsed().as_secs_f64());
        let outcome = |label: &str, message: String| {
            self.metrics.requests.with_label_values(&[label]).inc();
            ErrorReply {
                kind: label.into(),
                message,
            }
        };
        let Some(set) = set else {
            return Err(outcome(
                "unavailable",
                format!(
                    "candidate set {} of step {} not published within {} ms",
                    share.tag,
                    req.step,
                    wait.as_millis()
                ),
            ));
        };
        if set.skip_verification {
            return Err(outcome(
                "skipped",
                "the sampler skipped verification for this step".into(),
            ));
        }
        // A sampler that de-duplicated its candidates published fewer than the `k` the
        // shares split: the coordinator then expects the part of this share that the set has,
        // and has dropped a share that starts past its end, which has nothing to score.
        let (start, end) = (
            share.start as usize,
            (share.end as usize).min(set.candidates.len()),
        );
        match set.candidates.get(start..end).filter(|a| !a.is_empty()) {
            Some(actions) => Ok(actions.to_vec()),
            None => Err(outcome(
                "skipped",
                format!(
                    "the published set has {} candidates, the share starts at {start}",
                    set.candidates.len()
                ),
            )),
        }
    }

    fn model_error(&self, message: String) -> ErrorReply {
        self.metrics
            .requests
            .with_label_values(&["model_error"])
            .inc();
        ErrorReply {
            kind: "model".into(),
            message,
        }
    }

    /// Takes `req`'s candidates (waiting for a published share) and scores them against
    /// `scene`, on the calling blocking thread.
    fn score_share(
        &self,
        req: &ScoreRequest,
        scene: &S::Scene,
        received: Instant,
        scene_wait: Duration,
        fetched: bool,
    ) -> Result<ScoreReply, ErrorReply> {
        let actions = self.share_of(req, received)?;
        // A share of a set shorter than the `k` it was split from holds fewer.
        let n = actions.len();
        // Acquired here rather than before the wait, so a share waiting for the sampler does
        // not hold the model from another robot's scene.
        let permit = futures::executor::block_on(self.compute.acquire())
            .map_err(|e| self.model_error(e.to_string()))?;
        let t = Instant::now();
        let scored = self
            .scorer
            .score(scene, &actions)
            .map_err(|e| self.model_error(e.to_string()))?;
        drop(permit);
        let score_time = t.elapsed();
        if scored.scores.len() != n {
            return Err(self.model_error(format!(
                "the model returned {} scores for {n} candidates",
                scored.scores.len()
            )));
        }
        if let Some(i) = scored.scores.iter().position(|s| !s.is_finite()) {
            return Err(self.model_error(format!(
                "the model returned a non-finite score for candidate {i}"
            )));
        }
        self.metrics.score.observe(score_time.as_secs_f64());
        self.metrics.candidates.inc_by(n as u64);
        self.metrics.requests.with_label_values(&["ok"]).inc();
        tracing::debug!(score_ms = score_time.as_secs_f32() * 1e3, "scored");
        Ok(ScoreReply {
            replica: self.config.id.clone(),
            scores: scored.scores,
            reasoning: scored.reasoning,
            scene_wait_ms: scene_wait.as_secs_f32() * 1e3,
            score_ms: score_time.as_secs_f32() * 1e3,
            fetched_observation: fetched,
        })
    }

    /// Decodes and checks a score request; returns it with the number of candidates it asks
    /// to score.
    fn read_request(&self, bytes: &[u8]) -> Result<(ScoreRequest, usize), ErrorReply> {
        let limits = &self.config.limits;
        validate::check_message_size("score request", bytes.len(), limits)
            .map_err(|e| self.reject(e))?;
        let req: ScoreRequest = internal::decode(bytes).map_err(|e| {
            self.reject(InputError::Malformed {
                message: e.to_string(),
            })
        })?;
        validate::check_id("robot", &req.robot, limits).map_err(|e| self.reject(e))?;
        let n = match (&req.published, req.candidates.len()) {
            (None, n) => {
                if n == 0 || n > limits.max_k as usize {
                    return Err(self.reject(InputError::OutOfRange {
                        field: "candidates".into(),
                        value: n.to_string(),
                        allowed: format!("[1, {}]", limits.max_k),
                    }));
                }
                n
            }
            (Some(share), 0) => {
                if share.start >= share.end || share.end > limits.max_k {
                    return Err(self.reject(InputError::OutOfRange {
                        field: "published".into(),
                        value: format!("{}..{}", share.start, share.end),
                        allowed: format!("a non-empty range within 0..{}", limits.max_k),
                    }));
                }
                (share.end - share.start) as usize
            }
            (Some(_), _) => {
                return Err(self.reject(InputError::Malformed {
                    message: "a score request carries candidates or names published ones, \
                              not both"
                        .into(),
                }))
            }
        };
        if let Some(i) = req.candidates.iter().position(|c| !c.action.is_finite()) {
            return Err(self.reject(InputError::NonFinite {
                field: format!("candidates[{i}].action"),
                index: i,
            }));
        }
        Ok((req, n))
    }

    async fn answer(self: Arc<Self>, bytes: Vec<u8>, responder: Responder) {
        let (req, n) = match self.read_request(&bytes) {
            Ok(read) => read,
            Err(e) => return responder.send::<ScoreReply>(Err(e)),
        };
        let span = tracing::info_span!("score", robot = %req.robot, step = req.step, n);
        async move {
            tracing::debug!("request received");
            let received = Instant::now();
            // The scene is usually encoded before a published share arrives, so it is awaited
            // first, and the share on the thread that scores it.
            let obtained = self
                .cache
                .obtain(&self.session, &req.robot, req.step, self.patience)
                .await;
            let (scene, fetched) = match obtained {
                Ok(got) => got,
                Err(e) => {
                    self.metrics
                        .requests
                        .with_label_values(&["unavailable"])
                        .inc();
                    return responder.send::<ScoreReply>(Err(ErrorReply {
                        kind: "unavailable".into(),
                        message: e.to_string(),
                    }));
                }
            };
            let scene_wait = received.elapsed();
            if fetched {
                self.metrics.fetched.inc();
            }
            self.metrics.scene_wait.observe(scene_wait.as_secs_f64());

            // The scoring thread sends the reply itself: handing it back to this task first
            // would cost one more thread wake-up on the step's critical path.
            let (ctx, span) = (self.clone(), tracing::Span::current());
            tokio::task::spawn_blocking(move || {
                span.in_scope(|| {
                    responder.send(ctx.score_share(&req, &scene, received, scene_wait, fetched))
                })
            });
        }
        .instrument(span)
        .await
    }
}

/// A published candidate set, checked as a score request's candidates are.
fn read_candidate_set(bytes: &[u8], limits: &Limits) -> Result<CandidateSet, InputError> {
    validate::check_message_size("candidate set", bytes.len(), limits)?;
    let set: CandidateSet = internal::decode(bytes).map_err(|e| InputError::Malformed {
        message: e.to_string(),
    })?;
    validate::check_id("robot", &set.robot, limits)?;
    let n = set.candidates.len();
    if n == 0 || n > limits.max_k as usize {
        return Err(InputError::OutOfRange {
            field: "candidates".into(),
            value: n.to_string(),
            allowed: format!("[1, {}]", limits.max_k),
        });
    }
    if let Some(i) = set.candidates.iter().position(|a| !a.is_finite()) {
        return Err(InputError::NonFinite {
            field: format!("candidates[{i}]"),
            index: i,
        });
    }
    Ok(set)
}
