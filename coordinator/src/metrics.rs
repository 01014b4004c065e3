//! The coordinator's Prometheus metrics, each described once.

use prometheus::{
    Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry,
};
use verispace_common::telemetry::LATENCY_BUCKETS;

pub struct Metrics {
    /// From the observation's arrival to the action's publication.
    pub step: Histogram,
    /// Per stage: sample, verify, select, publish.
    pub stage: HistogramVec,
    /// Steps by outcome: verified, degraded, fallback, skipped.
    pub steps: IntCounterVec,
    pub candidates_scored: IntCounter,
    pub replica_timeouts: IntCounterVec,
    pub replica_errors: IntCounterVec,
    /// Scoring latency per replica as the coordinator sees it: from the moment it has the
    /// candidates (an early share was sent before) or sends a re-dispatch, to the reply.
    pub replica_latency: HistogramVec,
    pub redispatches: IntCounter,
    /// Steps whose shares went out early, by whether they served as the first attempts.
    pub early_shares: IntCounterVec,
    pub fallbacks: IntCounterVec,
    pub sampler_errors: IntCounter,
    pub superseded: IntCounter,
    pub rejected: IntCounterVec,
    pub live_replicas: IntGauge,
    pub live_samplers: IntGauge,
    pub observations_served: IntCounter,
}

/// The `outcome` labels of `verispace_steps_total`: verified (every candidate scored),
/// skipped (the sampler's samples agreed), degraded (some scored), fallback (none scored).
pub const STEP_OUTCOMES: [&str; 4] = ["verified", "skipped", "degraded", "fallback"];

impl Metrics {
    /// Registers every metric and exports the labelled ones whose labels are known up front at
    /// zero, so dashboards and alerts see them before the first event.
    pub fn new(registry: &Registry, fallback_policy: &str) -> Self {
        let m = Self::register(registry);
        for stage in ["sample", "verify", "select", "publish"] {
            m.stage.with_label_values(&[stage]);
        }
        for outcome in STEP_OUTCOMES {
            m.steps.with_label_values(&[outcome]);
        }
        for outcome in ["used", "dropped"] {
            m.early_shares.with_label_values(&[outcome]);
        }
        m.fallbacks.with_label_values(&[fallback_policy]);
        m
    }

    /// Exports a replica's labelled metrics at zero when it joins.
    pub fn replica_joined(&self, replica: &str) {
        self.replica_timeouts.with_label_values(&[replica]);
        self.replica_errors.with_label_values(&[replica]);
        self.replica_latency.with_label_values(&[replica]);
    }

    fn register(registry: &Registry) -> Self {
        fn reg<T: prometheus::core::Collector + Clone + 'static>(r: &Registry, m: T) -> T {
            r.register(Box::new(m.clone()))
                .expect("metric names are unique");
            m
        }
        let hist_opts = |name: &str, help: &str| {
            HistogramOpts::new(name, help).buckets(LATENCY_BUCKETS.to_vec())
        };
        let r = registry;
        Metrics {
            step: reg(r, Histogram::with_opts(hist_opts(
                "verispace_step_duration_seconds",
                "Control step latency, from the observation's arrival to the action's publication.",
            )).expect("metric")),
            stage: reg(r, HistogramVec::new(
                hist_opts("verispace_stage_duration_seconds", "Time spent per stage of a step (sample, verify, select, publish)."),
                &["stage"],
            ).expect("metric")),
            steps: reg(r, IntCounterVec::new(
                Opts::new("verispace_steps_total", "Steps answered, by outcome (verified, degraded, fallback, skipped)."),
                &["outcome"],
            ).expect("metric")),
            candidates_scored: reg(r, IntCounter::new(
                "verispace_candidates_scored_total", "Candidates that received a score from a replica.",
            ).expect("metric")),
            replica_timeouts: reg(r, IntCounterVec::new(
                Opts::new("verispace_replica_timeouts_total", "Score requests that missed their share of the step deadline."),
                &["replica"],
            ).expect("metric")),
            replica_errors: reg(r, IntCounterVec::new(
                Opts::new("verispace_replica_errors_total", "Score requests that failed (error reply, bad reply, replica gone)."),
                &["replica"],
            ).expect("metric")),
            replica_latency: reg(r, HistogramVec::new(
                hist_opts("verispace_replica_score_duration_seconds", "Time from the step's candidates (or a re-dispatch) to a replica's scores, per replica."),
                &["replica"],
            ).expect("metric")),
            redispatches: reg(r, IntCounter::new(
                "verispace_redispatches_total", "Candidate subsets sent to another replica after a failure or timeout.",
            ).expect("metric")),
            early_shares: reg(r, IntCounterVec::new(
                Opts::new(
                    "verispace_early_shares_total",
                    "Steps whose replica shares were sent when the step started, by outcome: used (they were the first attempts) or dropped (the sampler skipped verification or failed).",
                ),
                &["outcome"],
            ).expect("metric")),
            fallbacks: reg(r, IntCounterVec::new(
                Opts::new("verispace_fallbacks_total", "Steps answered with the fallback action, by fallback policy."),
                &["policy"],
            ).expect("metric")),
            sampler_errors: reg(r, IntCounter::new(
                "verispace_sampler_errors_total", "Sample requests that failed or timed out.",
            ).expect("metric")),
            superseded: reg(r, IntCounter::new(
                "verispace_superseded_drops_total",
                "Observations dropped unanswered because a newer one from the same robot replaced them.",
            ).expect("metric")),
            rejected: verispace_common::telemetry::rejected_inputs(r),
            live_replicas: reg(r, IntGauge::new("verispace_live_replicas", "Verifier replicas currently alive.").expect("metric")),
            live_samplers: reg(r, IntGauge::new("verispace_live_samplers", "Samplers currently alive.").expect("metric")),
            observations_served: reg(r, IntCounter::new(
                "verispace_store_observations_served_total",
                "Stored observations served to replicas or samplers that missed the robot's publication.",
            ).expect("metric")),
        }
    }
}
