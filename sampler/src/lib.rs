//! The sampler process: a zenoh queryable that proposes `k` candidate actions for an
//! observation, with `k` and the temperature chosen per request.
//!
//! The policy is a [`Policy`]: an OpenVLA REST deployment ([`openvla`]) or the project's own
//! base policy in-process ([`native`]), optionally wrapped in RoboMonkey-style Gaussian
//! augmentation ([`augment`]). The sampler receives observations from
//! the robots' own publications (see `verispace_common::observation_cache`); requests carry only
//! the robot, the step, `k` and the temperature.

pub mod augment;
pub mod native;
pub mod openvla;
pub mod policy;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::future::{BoxFuture, Shared};
use futures::FutureExt;
use prometheus::{HistogramOpts, HistogramVec, IntCounter, IntCounterVec, Opts, Registry};
use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use verispace_common::internal::{self, CandidateSet, ErrorReply, SampleReply, SampleRequest};
use verispace_common::net::ZenohSettings;
use verispace_common::observation_cache::{ObservationCache, Patience};
use verispace_common::{keys, telemetry, validate, Limits, Observation};

pub use policy::{Policy, PolicyError, Proposal};

/// Which backend serves the proposals.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// A running OpenVLA REST server (`[policy.openvla]`).
    #[default]
    Openvla,
    /// The project's own base policy, loaded from a checkpoint (`[policy.native]`).
    Native,
}

/// The policy backend and the settings of each. Every backend has its own table, so that the
/// defaults of one never leak into another's when configuration layers are merged.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// The backend that serves: `"openvla"` or `"native"`.
    pub backend: Backend,
    /// Settings of the OpenVLA REST backend.
    pub openvla: openvla::OpenVlaConfig,
    /// Settings of the native backend.
    pub native: native::NativeConfig,
}

/// The sampler's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// This sampler's id, unique in the deployment; part of its key expressions.
    pub id: String,
    /// How to join the zenoh network.
    pub zenoh: ZenohSettings,
    /// Address of the `/metrics`, `/health` and `/ready` endpoints.
    pub http_addr: SocketAddr,
    /// Input limits (message size, `k`, temperature, ...).
    pub limits: Limits,
    /// The policy backend.
    pub policy: PolicyConfig,
    /// Gaussian augmentation on top of the backend; unset serves the backend's samples as is.
    pub augmentation: Option<augment::AugmentConfig>,
    /// Observations kept per robot for requests that arrive after newer ones.
    pub cache_steps: usize,
    /// How long a request waits for the robot's publication before fetching it, in ms.
    pub arrival_grace_ms: u64,
    /// Time allowed to fetch an observation from the coordinator's store, in ms.
    pub fetch_timeout_ms: u64,
    /// Start sampling the moment an observation arrives, with this `k` and temperature,
    /// instead of when the coordinator asks. The coordinator's request then finds the
    /// proposal under way, which takes the observation's trip to the coordinator and one hop
    /// off every step. A request with another `k` or temperature is sampled afresh (and the
    /// speculative work is wasted), so set these to the coordinator's, and enable it only on a
    /// sampler that serves its robots alone: with several samplers, each would sample every
    /// observation.
    pub speculate: Option<Speculate>,
}

/// The request a sampler anticipates for every observation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Speculate {
    pub k: u32,
    pub temperature: f32,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            id: "sampler-0".into(),
            zenoh: ZenohSettings::default(),
            http_addr: "127.0.0.1:9101".parse().expect("literal address"),
            limits: Limits::default(),
            policy: PolicyConfig::default(),
            augmentation: None,
            cache_steps: 4,
            arrival_grace_ms: 50,
            fetch_timeout_ms: 500,
            speculate: None,
        }
    }
}

/// Why the sampler could not run.
#[derive(Debug, thiserror::Error)]
pub enum SamplerError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Net(#[from] verispace_common::net::NetError),
    #[error("zenoh: {0}")]
    Zenoh(#[from] zenoh::Error),
    #[error("metrics endpoint: {0}")]
    Http(#[from] std::io::Error),
}

/// Builds the policy the configuration describes.
pub fn build_policy(config: &Config) -> Result<Arc<dyn Policy>, SamplerError> {
    let policy = &config.policy;
    let backend = match policy.backend {
        Backend::Openvla => Box::new(
            openvla::OpenVla::new(policy.openvla.clone())
                .map_err(|e| SamplerError::Config(e.to_string()))?,
        ) as Box<dyn Policy>,
        Backend::Native => Box::new(
            native::NativePolicy::new(&policy.native)
                .map_err(|e| SamplerError::Config(e.to_string()))?,
        ),
    };
    Ok(match &config.augmentation {
        Some(a) => Arc::new(
            augment::Augmented::new(backend, a.clone())
                .map_err(|e| SamplerError::Config(e.to_string()))?,
        ),
        None => Arc::from(backend),
    })
}

/// What the sampler keeps per observation: the observation and, when speculating, the
/// proposal under way for the anticipated request.
struct Prepared {
    obs: Arc<Observation>,
    speculative: Option<(
        Speculate,
        Shared<BoxFuture<'static, Result<Proposal, String>>>,
    )>,
}

struct Metrics {
    speculative: IntCounter,
    requests: IntCounterVec,
    duration: HistogramVec,
    rejected: IntCounterVec,
}

impl Metrics {
    fn new(registry: &Registry) -> Self {
        let requests = IntCounterVec::new(
            Opts::new(
                "verispace_sampler_requests_total",
                "Sample requests by outcome (ok, rejected, unavailable, policy_error).",
            ),
            &["outcome"],
        )
        .expect("metric");
        let duration = HistogramVec::new(
            HistogramOpts::new(
                "verispace_sampler_duration_seconds",
                "Time to answer a sample request, by stage (wait, policy).",
            )
            .buckets(telemetry::LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("metric");
        registry
            .register(Box::new(requests.clone()))
            .expect("register");
        registry
            .register(Box::new(duration.clone()))
            .expect("register");
        let speculative = IntCounter::new(
            "verispace_sampler_speculative_hits_total",
            "Requests answered by a proposal started when the observation arrived.",
        )
        .expect("metric");
        registry
            .register(Box::new(speculative.clone()))
            .expect("register");
        Metrics {
            speculative,
            requests,
            duration,
            rejected: telemetry::rejected_inputs(registry),
        }
    }
}

/// Runs a sampler serving `policy` until `shutdown` is cancelled.
pub async fn run(
    config: Config,
    policy: Arc<dyn Policy>,
    shutdown: CancellationToken,
) -> Result<(), SamplerError> {
    validate::check_id("id", &config.id, &config.limits)
        .map_err(|e| SamplerError::Config(e.to_string()))?;
    if let Some(s) = &config.speculate {
        validate::check_k(s.k, &config.limits)
            .map_err(|e| SamplerError::Config(format!("speculate: {e}")))?;
        validate::check_temperature(s.temperature, &config.limits)
            .map_err(|e| SamplerError::Config(format!("speculate: {e}")))?;
    }
    let registry = Registry::new();
    let metrics = Arc::new(Metrics::new(&registry));
    let ready = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let probe = ready.clone();
    let (_addr, http) = telemetry::serve_http(
        config.http_addr,
        registry,
        Arc::new(move || probe.load(std::sync::atomic::Ordering::Relaxed)),
        shutdown.clone().cancelled_owned(),
    )
    .await?;

    let session = config.zenoh.open().await?;
    let prepare = {
        let (policy, speculate) = (policy.clone(), config.speculate);
        Arc::new(move |obs: Arc<Observation>| {
            let speculative = speculate.map(|s| {
                let (policy, obs) = (policy.clone(), obs.clone());
                let work = tokio::spawn(async move {
                    policy
                        .propose(&obs, s.k as usize, s.temperature)
                        .await
                        .map_err(|e| e.to_string())
                });
                let shared = async move { work.await.map_err(|e| e.to_string()).and_then(|r| r) }
                    .boxed()
                    .shared();
                (s, shared)
            });
            async move { Ok(Arc::new(Prepared { obs, speculative })) }.boxed()
        })
    };
    let cache: Arc<ObservationCache<Prepared>> =
        ObservationCache::new(config.cache_steps, config.limits.clone(), prepare);
    let feed = cache
        .clone()
        .start_feed(&session, metrics.rejected.clone(), shutdown.clone())
        .await?;
    let patience = Patience {
        arrival_grace: Duration::from_millis(config.arrival_grace_ms),
        fetch_timeout: Duration::from_millis(config.fetch_timeout_ms),
    };
    let config = Arc::new(config);
    let (serving, serving_policy, serving_config) =
        (session.clone(), policy.clone(), config.clone());
    // Declared before the liveliness token, so a coordinator that sees the sampler alive
    // finds it answering.
    let _queryable = verispace_common::net::answer_internal_queries(
        &session,
        &keys::sampler(&config.id),
        "sample",
        move |bytes, responder| {
            let (policy, cache, session, metrics, config) = (
                serving_policy.clone(),
                cache.clone(),
                serving.clone(),
                metrics.clone(),
                serving_config.clone(),
            );
            async move {
                responder.send(
                    answer(
                        &bytes, &config, &*policy, &cache, &session, patience, &metrics,
                    )
                    .await,
                )
            }
        },
    )
    .await?;
    let _token = session
        .liveliness()
        .declare_token(keys::sampler_alive(&config.id))
        .await?;
    ready.store(true, std::sync::atomic::Ordering::Relaxed);
    tracing::info!(id = %config.id, policy = policy.name(), "sampler ready");
    shutdown.cancelled().await;
    feed.abort();
    let _ = session.close().await;
    let _ = http.await;
    Ok(())
}

async fn answer(
    bytes: &[u8],
    config: &Config,
    policy: &dyn Policy,
    cache: &ObservationCache<Prepared>,
    session: &zenoh::Session,
    patience: Patience,
    metrics: &Metrics,
) -> Result<SampleReply, ErrorReply> {
    let reject = |e: validate::InputError| {
        metrics.rejected.with_label_values(&[e.reason()]).inc();
        metrics.requests.with_label_values(&["rejected"]).inc();
        ErrorReply {
            kind: e.reason().into(),
            message: e.to_string(),
        }
    };
    validate::check_message_size("sample request", bytes.len(), &config.limits).map_err(reject)?;
    let req: SampleRequest = internal::decode(bytes).map_err(|e| {
        reject(validate::InputError::Malformed {
            message: e.to_string(),
        })
    })?;
    validate::check_id("robot", &req.robot, &config.limits).map_err(reject)?;
    validate::check_k(req.k, &config.limits).map_err(reject)?;
    validate::check_temperature(req.temperature, &config.limits).map_err(reject)?;

    let span = tracing::info_span!("sample", robot = %req.robot, step = req.step, k = req.k);
    async move {
        tracing::debug!("request received");
        let t0 = Instant::now();
        let (prepared, _fetched) = cache
            .obtain(session, &req.robot, req.step, patience)
            .await
            .map_err(|e| {
                metrics.requests.with_label_values(&["unavailable"]).inc();
                ErrorReply {
                    kind: "unavailable".into(),
                    message: e.to_string(),
                }
            })?;
        let t1 = Instant::now();
        metrics
            .duration
            .with_label_values(&["wait"])
            .observe((t1 - t0).as_secs_f64());
        let anticipated = prepared
            .speculative
            .as_ref()
            .filter(|(s, _)| s.k == req.k && s.temperature == req.temperature)
            .map(|(_, work)| work.clone());
        let proposal = match anticipated {
            Some(work) => {
                metrics.speculative.inc();
                work.await
            }
            None => policy
                .propose(&prepared.obs, req.k as usize, req.temperature)
                .await
                .map_err(|e| e.to_string()),
        }
        .map_err(|e| {
            metrics.requests.with_label_values(&["policy_error"]).inc();
            ErrorReply {
                kind: "policy".into(),
                message: e,
            }
        })?;
        metrics
            .duration
            .with_label_values(&["policy"])
            .observe(t1.elapsed().as_secs_f64());
        let mut candidates = proposal.candidates;
        candidates.truncate(req.k as usize);
        if let Some(i) = candidates.iter().position(|a| !a.is_finite()) {
            metrics.requests.with_label_values(&["policy_error"]).inc();
            return Err(ErrorReply {
                kind: "policy".into(),
                message: format!("candidate {i} is not finite"),
            });
        }
        if candidates.is_empty() {
            metrics.requests.with_label_values(&["policy_error"]).inc();
            return Err(ErrorReply {
                kind: "policy".into(),
                message: "the policy proposed no candidate".into(),
            });
        }
        metrics.requests.with_label_values(&["ok"]).inc();
        tracing::debug!(candidates = candidates.len(), "proposal ready");
        if let Some(tag) = req.publish_tag {
            // Published before the reply leaves: the replicas waiting on it are the critical
            // path, the coordinator only needs the candidates for its record.
            let set = CandidateSet {
                robot: req.robot.clone(),
                step: req.step,
                tag,
                candidates: candidates.clone(),
                skip_verification: proposal.skip_verification,
            };
            if let Err(e) = session
                .put(keys::candidates(&req.robot), internal::encode(&set))
                .express(true)
                .await
            {
                // The replicas' shares then time out and the coordinator sends the
                // candidates itself.
                tracing::warn!(error = %e, "could not publish the candidate set");
            }
        }
        Ok(SampleReply {
            candidates,
            skip_verification: proposal.skip_verification,
        })
    }
    .instrument(span)
    .await
}
