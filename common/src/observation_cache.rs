//! Per-observation work that starts the moment a robot publishes, shared by whoever needs it.
//!
//! Samplers and verifier replicas subscribe to every robot's observations themselves instead
//! of receiving them inside the coordinator's queries: the 100 KB to 1 MB of RGB-D crosses the
//! network once, in parallel with everything else, and the expensive per-observation work (a
//! replica's scene encoding) runs while the sampler is still sampling. When the coordinator's
//! query arrives, the result is usually ready; if it is still being computed the query waits for
//! it, and if the observation never arrived (a replica that joined late, a lost sample) it is
//! fetched from the coordinator's store under [`keys::stored_observation`].

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::future::{BoxFuture, FutureExt, Shared};
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use zenoh::query::{ConsolidationMode, QueryTarget};

use crate::keys;
use crate::observation::Observation;
use crate::protocol;
use crate::validate::{InputError, Limits};

/// Why the prepared value for an observation is unavailable.
#[derive(Clone, Debug, thiserror::Error)]
pub enum PrepareError {
    #[error("observation {robot}/{step} was neither received nor available from the coordinator's store: {detail}")]
    Unavailable {
        robot: String,
        step: u64,
        detail: String,
    },
    #[error("stored observation {robot}/{step} is invalid: {error}")]
    Invalid {
        error: InputError,
        robot: String,
        step: u64,
    },
    #[error("preparing observation {robot}/{step} failed: {detail}")]
    Failed {
        robot: String,
        step: u64,
        detail: String,
    },
}

/// The work to do on each valid observation, e.g. a replica's scene encoding.
pub type PrepareFn<T> =
    Arc<dyn Fn(Arc<Observation>) -> BoxFuture<'static, Result<Arc<T>, String>> + Send + Sync>;

type Pending<T> = Shared<BoxFuture<'static, Result<Arc<T>, PrepareError>>>;

/// One cached observation: its step, its capture time and the work on it.
struct Slot<T> {
    step: u64,
    stamp_ns: u64,
    pending: Pending<T>,
}

/// Bounded cache of prepared observations, keyed by robot and step.
pub struct ObservationCache<T> {
    /// Per robot, the most recent steps in arrival order; bounded by `keep` so a robot that
    /// publishes faster than it is served cannot grow memory.
    slots: Mutex<HashMap<String, VecDeque<Slot<T>>>>,
    /// Woken on every insertion, for queries that overtook the publication.
    arrived: Notify,
    keep: usize,
    prepare: PrepareFn<T>,
    limits: Limits,
}

/// How long to wait for an observation that has not arrived yet, and for a fetch.
#[derive(Clone, Copy, Debug)]
pub struct Patience {
    /// Time to wait for the robot's own publication before fetching.
    pub arrival_grace: Duration,
    /// Time allowed for fetching from the coordinator's store.
    pub fetch_timeout: Duration,
}

impl<T: Send + Sync + 'static> ObservationCache<T> {
    pub fn new(keep: usize, limits: Limits, prepare: PrepareFn<T>) -> Arc<Self> {
        Arc::new(ObservationCache {
            slots: Mutex::new(HashMap::new()),
            arrived: Notify::new(),
            keep: keep.max(1),
            prepare,
            limits,
        })
    }

    /// Starts preparing `obs` (already validated) and remembers the result.
    ///
    /// A robot that restarts counts its steps from 0 again. An observation of a lower step
    /// than the robot's newest cached one but captured after it is such a restart (a late
    /// duplicate of an old step was captured before), and the robot's cached steps are
    /// forgotten: they belong to the previous run, and keeping them would both answer the new
    /// run's steps with the old run's observations and evict every new, lower step on arrival.
    pub fn offer(&self, obs: Observation) {
        let (robot, step, stamp_ns) = (obs.robot.clone(), obs.step, obs.stamp_ns);
        let work = (self.prepare)(Arc::new(obs));
        let handle = tokio::spawn(work);
        let (r, s) = (robot.clone(), step);
        let pending = async move {
            match handle.await {
                Ok(Ok(v)) => Ok(v),
                Ok(Err(detail)) => Err(PrepareError::Failed {
                    robot: r,
                    step: s,
                    detail,
                }),
                Err(join) => Err(PrepareError::Failed {
                    robot: r,
                    step: s,
                    detail: join.to_string(),
                }),
            }
        }
        .boxed()
        .shared();
        {
            let mut slots = self.slots.lock().expect("cache lock");
            let q = slots.entry(robot.clone()).or_default();
            let newest = q.iter().max_by_key(|slot| slot.step);
            if newest.is_some_and(|n| step < n.step && stamp_ns > n.stamp_ns) {
                tracing::info!(
                    %robot,
                    step,
                    "the robot counts its steps again from a lower one: forgetting its cached steps"
                );
                q.clear();
            }
            q.retain(|slot| slot.step != step);
            q.push_back(Slot {
                step,
                stamp_ns,
                pending,
            });
            while q.len() > self.keep {
                // Evict the oldest step, not the oldest arrival: a late duplicate of an old
                // step must not push out the newest.
                let oldest = q
                    .iter()
                    .enumerate()
                    .min_by_key(|(_, slot)| slot.step)
                    .map(|(i, _)| i);
                if let Some(i) = oldest {
                    q.remove(i);
                }
            }
        }
        self.arrived.notify_waiters();
    }

    fn lookup(&self, robot: &str, step: u64) -> Option<Pending<T>> {
        let slots = self.slots.lock().expect("cache lock");
        slots
            .get(robot)?
            .iter()
            .find(|slot| slot.step == step)
            .map(|slot| slot.pending.clone())
    }

    /// The prepared value for `robot`'s `step`: from the cache, after waiting up to
    /// `patience.arrival_grace` for the publication, or fetched from the coordinator's store.
    /// The flag says whether it was fetched.
    pub async fn obtain(
        &self,
        session: &zenoh::Session,
        robot: &str,
        step: u64,
        patience: Patience,
    ) -> Result<(Arc<T>, bool), PrepareError> {
        if let Some(p) = self.wait_for(robot, step, patience.arrival_grace).await {
            return p.await.map(|v| (v, false));
        }
        let obs = self
            .fetch(session, robot, step, patience.fetch_timeout)
            .await?;
        self.offer(obs);
        let p = self
            .lookup(robot, step)
            .ok_or_else(|| PrepareError::Unavailable {
                robot: robot.into(),
                step,
                detail: "evicted right after fetching; the robot is far ahead of this query".into(),
            })?;
        p.await.map(|v| (v, true))
    }

    async fn wait_for(&self, robot: &str, step: u64, grace: Duration) -> Option<Pending<T>> {
        let deadline = tokio::time::Instant::now() + grace;
        loop {
            // Register interest before looking, so an insertion between the two is not missed.
            let notified = self.arrived.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if let Some(p) = self.lookup(robot, step) {
                return Some(p);
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return None;
            }
        }
    }

    async fn fetch(
        &self,
        session: &zenoh::Session,
        robot: &str,
        step: u64,
        timeout: Duration,
    ) -> Result<Observation, PrepareError> {
        let unavailable = |detail: String| PrepareError::Unavailable {
            robot: robot.into(),
            step,
            detail,
        };
        let replies = session
            .get(keys::stored_observation(robot, step))
            .target(QueryTarget::BestMatching)
            .consolidation(ConsolidationMode::None)
            .express(true)
            .timeout(timeout)
            .await
            .map_err(|e| unavailable(e.to_string()))?;
        let mut last_err = "no coordinator answered".to_string();
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    let bytes = sample.payload().to_bytes();
                    return protocol::decode_observation(&bytes, robot, &self.limits).map_err(
                        |error| PrepareError::Invalid {
                            error,
                            robot: robot.into(),
                            step,
                        },
                    );
                }
                Err(e) => last_err = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
            }
        }
        Err(unavailable(last_err))
    }

    /// Subscribes to every robot's observations, then offers each valid one from a background
    /// task until `shutdown`; invalid ones are logged and counted in `rejected` (the
    /// [`crate::telemetry::rejected_inputs`] counter) by reason.
    /// The subscription is in place when this returns, so a process can announce itself
    /// afterwards without missing the next publication.
    pub async fn start_feed(
        self: Arc<Self>,
        session: &zenoh::Session,
        rejected: prometheus::IntCounterVec,
        shutdown: CancellationToken,
    ) -> Result<tokio::task::JoinHandle<()>, zenoh::Error> {
        let sub = session.declare_subscriber(keys::ALL_OBSERVATIONS).await?;
        Ok(tokio::spawn(async move {
            loop {
                let sample = tokio::select! {
                    _ = shutdown.cancelled() => return,
                    s = sub.recv_async() => match s { Ok(s) => s, Err(_) => return },
                };
                let key = sample.key_expr().as_str();
                let Some(robot) = keys::robot_of(key) else {
                    continue;
                };
                let bytes = sample.payload().to_bytes();
                match protocol::decode_observation(&bytes, robot, &self.limits) {
                    Ok(obs) => {
                        tracing::debug!(robot, step = obs.step, "observation received");
                        self.offer(obs)
                    }
                    Err(e) => {
                        rejected.with_label_values(&[e.reason()]).inc();
                        tracing::warn!(robot, error = %e, "observation refused");
                    }
                }
            }
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{Camera, Depth, Intrinsics, RobotState};

    fn observation(step: u64, stamp_ns: u64) -> Observation {
        Observation {
            v: protocol::PROTOCOL_VERSION,
            robot: "r".into(),
            step,
            stamp_ns,
            instruction: "put carrot on plate".into(),
            camera: Camera {
                width: 1,
                height: 1,
                rgb: vec![0; 3],
                depth: Depth::from_metres(&[1.0]),
                intrinsics: Intrinsics {
                    fx: 1.0,
                    fy: 1.0,
                    cx: 0.5,
                    cy: 0.5,
                },
                extrinsics: [0.0; 16],
            },
            wrist_camera: None,
            state: RobotState {
                ee_position: [0.0; 3],
                ee_orientation: [0.0, 0.0, 0.0, 1.0],
                gripper: 1.0,
            },
        }
    }

    /// A cache whose prepared value is the observation's capture time.
    fn stamps(keep: usize) -> Arc<ObservationCache<u64>> {
        ObservationCache::new(
            keep,
            Limits::default(),
            Arc::new(|obs: Arc<Observation>| async move { Ok(Arc::new(obs.stamp_ns)) }.boxed()),
        )
    }

    async fn stamp_of(cache: &ObservationCache<u64>, step: u64) -> Option<u64> {
        Some(*cache.lookup("r", step)?.await.ok()?)
    }

    #[tokio::test]
    async fn a_late_duplicate_is_evicted_and_a_restarted_robot_starts_afresh() {
        let cache = stamps(3);
        for (step, stamp) in [(10, 100), (11, 110), (12, 120)] {
            cache.offer(observation(step, stamp));
        }
        // An old step arriving late (captured before the cached ones) is the one evicted.
        cache.offer(observation(5, 50));
        assert_eq!(stamp_of(&cache, 5).await, None);
        assert_eq!(stamp_of(&cache, 10).await, Some(100));

        // The robot restarts and counts from 0: its new steps are kept, the old run's are gone,
        // so the new run's step 11 is never answered with the old run's observation.
        cache.offer(observation(0, 200));
        assert_eq!(stamp_of(&cache, 0).await, Some(200));
        assert_eq!(stamp_of(&cache, 12).await, None);
        for (step, stamp) in [(1, 210), (2, 220), (3, 230)] {
            cache.offer(observation(step, stamp));
        }
        assert_eq!(
            stamp_of(&cache, 0).await,
            None,
            "evicted as the oldest of four"
        );
        assert_eq!(stamp_of(&cache, 3).await, Some(230));
        assert_eq!(stamp_of(&cache, 11).await, None);
    }
}
