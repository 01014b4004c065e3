//! Splitting a step's candidates across the live replicas and collecting their scores under
//! the step deadline, re-dispatching a subset whose replica fails or runs out of its share.
//!
//! The first attempt at each subset can be sent when the step starts ([`send_shares`]),
//! naming its index range of the set the sampler will publish, so the candidates reach the
//! replicas straight from the sampler; re-dispatches carry the candidates themselves.
//!
//! The transport is a trait so the policy here can be tested without a network.

use std::collections::{HashMap, HashSet};
use std::time::Duration;

use futures::future::BoxFuture;
use futures::stream::{FuturesUnordered, StreamExt};
use tokio::time::Instant;
use verispace_common::internal::{IndexedAction, PublishedShare, ScoreReply, ScoreRequest};
use verispace_common::Action;

/// How one attempt at scoring a subset failed.
#[derive(Clone, Debug, PartialEq)]
pub enum AttemptError {
    /// No reply within the attempt's share of the deadline.
    Timeout,
    /// An error reply, an unreadable or inconsistent reply, or no reply at all (replica gone).
    Failed(String),
}

/// Sends one score request to one replica. The request leaves when `score` is called, so
/// that an early share is on its way before its candidates exist; the future only waits for
/// the reply, and dropping it abandons the attempt.
pub trait ScoreTransport: Send + Sync {
    fn score(
        &self,
        replica: &str,
        request: ScoreRequest,
        timeout: Duration,
    ) -> BoxFuture<'static, Result<ScoreReply, AttemptError>>;
}

/// The knobs of dispatching, from the coordinator's config.
#[derive(Clone, Copy, Debug)]
pub struct DispatchPolicy {
    /// Candidates per subset; 0 splits evenly, one subset per live replica.
    pub subset_size: usize,
    /// Fraction of the time left that one attempt may use, leaving the rest for a
    /// re-dispatch.
    pub replica_share: f32,
    /// No re-dispatch is started with less than this left before the deadline.
    pub min_attempt: Duration,
}

/// One attempt, for metrics and logs.
#[derive(Clone, Debug)]
pub struct Attempt {
    pub replica: String,
    pub elapsed: Duration,
    pub result: Result<(), AttemptError>,
    pub redispatch: bool,
}

/// What verification produced, per candidate index.
#[derive(Clone, Debug, Default)]
pub struct Verified {
    pub scores: Vec<Option<f32>>,
    pub scored_by: Vec<Option<String>>,
    pub reasoning: Vec<Option<String>>,
    pub attempts: Vec<Attempt>,
    /// Whether the first attempts were the [`EarlyShares`] given to `verify`.
    pub early_shares_used: bool,
}

/// Score requests sent when a step started, before its candidates existed: one per subset of
/// [`split`], each naming its range of the set the sampler publishes, in flight.
pub struct EarlyShares {
    k: usize,
    /// Each share's replica, its range of the `k` and its request, sent.
    shares: Vec<(String, std::ops::Range<usize>, InFlight)>,
}

/// A score request that has left, waiting for its reply.
type InFlight = BoxFuture<'static, Result<ScoreReply, AttemptError>>;

/// Sends each replica of `replicas` (the step's snapshot) its share of the `k` candidates the
/// sampler will publish under `tag`, split and assigned exactly as [`verify`] will split and
/// assign them, so that `verify` can take these requests as its first attempts.
#[allow(clippy::too_many_arguments)]
pub fn send_shares(
    transport: &dyn ScoreTransport,
    replicas: &[String],
    robot: &str,
    step: u64,
    k: usize,
    tag: u64,
    deadline: Instant,
    rotation: usize,
    policy: DispatchPolicy,
) -> EarlyShares {
    let wait = deadline.saturating_duration_since(Instant::now());
    let shares = if replicas.is_empty() {
        Vec::new()
    } else {
        split(k, replicas.len(), policy.subset_size)
    };
    let shares = shares
        .into_iter()
        .enumerate()
        .map(|(s, range)| {
            let replica = replicas[(s + rotation) % replicas.len()].clone();
            let request = ScoreRequest {
                robot: robot.to_string(),
                step,
                candidates: Vec::new(),
                published: Some(PublishedShare {
                    tag,
                    start: range.start as u32,
                    end: range.end as u32,
                    wait_ms: wait.as_millis().min(u32::MAX as u128) as u32,
                }),
            };
            let reply = transport.score(&replica, request, wait);
            (replica, range, reply)
        })
        .collect();
    EarlyShares { k, shares }
}

impl Verified {
    pub fn scored(&self) -> usize {
        self.scores.iter().filter(|s| s.is_some()).count()
    }
}

/// Contiguous index ranges of `k` candidates for `replicas` replicas: `subset_size` each, or
/// as even as possible when it is 0.
pub fn split(k: usize, replicas: usize, subset_size: usize) -> Vec<std::ops::Range<usize>> {
    if k == 0 {
        return Vec::new();
    }
    let size = if subset_size == 0 {
        k.div_ceil(replicas.max(1))
    } else {
        subset_size
    };
    (0..k)
        .step_by(size)
        .map(|start| start..(start + size).min(k))
        .collect()
}

/// Scores `candidates` on `replicas` (a snapshot of the live set), re-dispatching failed
/// subsets to replicas from `live_now` until `deadline`. Subsets go to replicas round-robin
/// starting at `rotation`, so consecutive steps spread the load. `early`, sent for this step
/// with the same replicas and rotation, provides the first attempts when the sampler returned
/// at most the `k` it was sent for; otherwise it is dropped and the subsets are sent here.
#[allow(clippy::too_many_arguments)]
pub async fn verify(
    transport: &dyn ScoreTransport,
    replicas: &[String],
    live_now: &(dyn Fn() -> Vec<String> + Send + Sync),
    robot: &str,
    step: u64,
    candidates: &[Action],
    deadline: Instant,
    rotation: usize,
    policy: DispatchPolicy,
    early: Option<EarlyShares>,
) -> Verified {
    let k = candidates.len();
    let mut out = Verified {
        scores: vec![None; k],
        scored_by: vec![None; k],
        reasoning: vec![None; k],
        attempts: Vec::new(),
        early_shares_used: false,
    };
    if replicas.is_empty() || k == 0 {
        return out;
    }
    // A sampler that returned fewer candidates than it was asked for (the augmentation's
    // de-duplication) published that shorter set: each replica scores the part of its share
    // the set has, and the shares past its end (the last ones, as the ranges ascend) are
    // dropped. The subsets are then the shares' ranges, so a failed one is re-dispatched
    // whole.
    let (subsets, mut sent): (Vec<std::ops::Range<usize>>, Vec<Option<InFlight>>) = match early {
        Some(e)
            if e.k >= k
                && e.shares.iter().enumerate().all(|(s, (replica, _, _))| {
                    *replica == replicas[(s + rotation) % replicas.len()]
                }) =>
        {
            out.early_shares_used = true;
            e.shares
                .into_iter()
                .filter(|(_, range, _)| range.start < k)
                .map(|(_, range, request)| (range.start..range.end.min(k), Some(request)))
                .unzip()
        }
        _ => split(k, replicas.len(), policy.subset_size)
            .into_iter()
            .map(|range| (range, None))
            .unzip(),
    };
    let mut in_flight: HashMap<String, usize> = HashMap::new();
    let mut failed: HashSet<String> = HashSet::new();
    let mut pending = FuturesUnordered::new();

    let launch = |subset: usize,
                  replica: String,
                  redispatch: bool,
                  sent: Option<InFlight>,
                  pending: &mut FuturesUnordered<_>| {
        let left = deadline.saturating_duration_since(Instant::now());
        let share = left.mul_f32(policy.replica_share.clamp(0.05, 1.0));
        let timeout = share.max(policy.min_attempt).min(left);
        let fut = match sent {
            // The attempt's share of the deadline starts now, as for a request sent now.
            Some(in_flight) => in_flight,
            None => {
                let request = ScoreRequest {
                    robot: robot.to_string(),
                    step,
                    candidates: subsets[subset]
                        .clone()
                        .map(|i| IndexedAction {
                            index: i as u32,
                            action: candidates[i],
                        })
                        .collect(),
                    published: None,
                };
                transport.score(&replica, request, timeout)
            }
        };
        let started = Instant::now();
        pending.push(async move {
            let r = match tokio::time::timeout(timeout, fut).await {
                Ok(r) => r,
                Err(_) => Err(AttemptError::Timeout),
            };
            (subset, replica, redispatch, started.elapsed(), r)
        });
    };

    for s in 0..subsets.len() {
        let replica = replicas[(s + rotation) % replicas.len()].clone();
        *in_flight.entry(replica.clone()).or_default() += 1;
        launch(s, replica, false, sent[s].take(), &mut pending);
    }

    loop {
        let next = tokio::select! {
            n = pending.next() => n,
            _ = tokio::time::sleep_until(deadline) => None,
        };
        let Some((subset, replica, redispatch, elapsed, result)) = next else {
            break;
        };
        *in_flight.entry(replica.clone()).or_default() -= 1;
        let range = subsets[subset].clone();
        let result = result.and_then(|reply| {
            if reply.scores.len() != range.len() {
                return Err(AttemptError::Failed(format!(
                    "{} scores for {} candidates",
                    reply.scores.len(),
                    range.len()
                )));
            }
            if reply.scores.iter().any(|s| !s.is_finite()) {
                return Err(AttemptError::Failed("non-finite score".into()));
            }
            if let Some(r) = &reply.reasoning {
                if r.len() != range.len() {
                    return Err(AttemptError::Failed(
                        "reasoning does not match the candidates".into(),
                    ));
                }
            }
            Ok(reply)
        });
        match result {
            Ok(reply) => {
                for (j, i) in range.enumerate() {
                    out.scores[i] = Some(reply.scores[j]);
                    out.scored_by[i] = Some(replica.clone());
                    out.reasoning[i] = reply.reasoning.as_ref().map(|r| r[j].clone());
                }
                out.attempts.push(Attempt {
                    replica,
                    elapsed,
                    result: Ok(()),
                    redispatch,
                });
            }
            Err(e) => {
                tracing::warn!(%replica, error = ?e, subset, "scoring attempt failed");
                out.attempts.push(Attempt {
                    replica: replica.clone(),
                    elapsed,
                    result: Err(e),
                    redispatch,
                });
                failed.insert(replica);
                let left = deadline.saturating_duration_since(Instant::now());
                if left < policy.min_attempt {
                    continue;
                }
                // The least-loaded live replica that has not failed this step takes over.
                let next = live_now()
                    .into_iter()
                    .filter(|r| !failed.contains(r))
                    .min_by_key(|r| (in_flight.get(r).copied().unwrap_or(0), r.clone()));
                if let Some(next) = next {
                    *in_flight.entry(next.clone()).or_default() += 1;
                    launch(subset, next, true, None, &mut pending);
                }
            }
        }
        if pending.is_empty() {
            break;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures::FutureExt;
    use std::sync::Mutex;

    #[test]
    fn split_is_balanced_or_fixed() {
        assert_eq!(split(8, 3, 0), vec![0..3, 3..6, 6..8]);
        assert_eq!(split(1, 3, 0), vec![0..1]);
        assert_eq!(split(32, 8, 0).len(), 8);
        assert_eq!(split(5, 1, 2), vec![0..2, 2..4, 4..5]);
        assert!(split(0, 4, 0).is_empty());
    }

    /// Scores each candidate by its first component (a published share's candidate `i` by
    /// `i`, as [`cands`] makes them, of a set of `published` candidates); replica "bad" always
    /// fails, replica "slow" never answers.
    struct Scripted {
        calls: Mutex<Vec<String>>,
        published: u32,
    }
    impl ScoreTransport for Scripted {
        fn score(
            &self,
            replica: &str,
            req: ScoreRequest,
            _t: Duration,
        ) -> BoxFuture<'static, Result<ScoreReply, AttemptError>> {
            self.calls.lock().unwrap().push(replica.to_string());
            let replica = replica.to_string();
            let published = self.published;
            async move {
                match replica.as_str() {
                    "bad" => Err(AttemptError::Failed("boom".into())),
                    "slow" => futures::future::pending().await,
                    _ => Ok(ScoreReply {
                        replica,
                        scores: match req.published {
                            Some(share) => (share.start..share.end.min(published))
                                .map(|i| i as f32)
                                .collect(),
                            None => req.candidates.iter().map(|c| c.action.0[0]).collect(),
                        },
                        reasoning: None,
                        scene_wait_ms: 0.0,
                        score_ms: 0.0,
                        fetched_observation: false,
                    }),
                }
            }
            .boxed()
        }
    }

    fn cands(k: usize) -> Vec<Action> {
        (0..k)
            .map(|i| Action([i as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
            .collect()
    }

    const POLICY: DispatchPolicy = DispatchPolicy {
        subset_size: 0,
        replica_share: 0.5,
        min_attempt: Duration::from_millis(5),
    };

    #[tokio::test]
    async fn failed_and_hung_subsets_are_redispatched() {
        let t = Scripted {
            calls: Mutex::new(vec![]),
            published: 0,
        };
        let replicas: Vec<String> = ["bad", "good", "slow"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let live = {
            let r = replicas.clone();
            move || r.clone()
        };
        let deadline = Instant::now() + Duration::from_millis(400);
        let v = verify(
            &t,
            &replicas,
            &live,
            "arm",
            1,
            &cands(9),
            deadline,
            0,
            POLICY,
            None,
        )
        .await;
        assert_eq!(v.scored(), 9, "{v:?}");
        assert!(v.scored_by.iter().all(|r| r.as_deref() == Some("good")));
        assert_eq!(v.scores[4], Some(4.0));
        let redispatched = v.attempts.iter().filter(|a| a.redispatch).count();
        assert_eq!(redispatched, 2, "{:?}", v.attempts);
        assert!(v
            .attempts
            .iter()
            .any(|a| a.replica == "slow" && a.result == Err(AttemptError::Timeout)));
    }

    #[tokio::test]
    async fn nothing_scored_when_every_replica_fails() {
        let t = Scripted {
            calls: Mutex::new(vec![]),
            published: 0,
        };
        let replicas = vec!["bad".to_string()];
        let live = || vec!["bad".to_string()];
        let deadline = Instant::now() + Duration::from_millis(100);
        let v = verify(
            &t,
            &replicas,
            &live,
            "arm",
            1,
            &cands(4),
            deadline,
            0,
            POLICY,
            None,
        )
        .await;
        assert_eq!(v.scored(), 0);
        assert_eq!(
            t.calls.lock().unwrap().len(),
            1,
            "a failed replica is not retried in the same step"
        );
    }

    #[tokio::test]
    async fn early_shares_are_the_first_attempts_when_the_assignment_matches() {
        let replicas: Vec<String> = ["a", "bad", "c"].iter().map(|s| s.to_string()).collect();
        let live = {
            let r = replicas.clone();
            move || r.clone()
        };
        // Shares of 8 at rotation 0: a 0..3, bad 3..6, c 6..8.
        for (sampled, rotation, used, calls, redispatched) in [
            // All three shares, bad's re-dispatched.
            (8, 0, true, 4, 1),
            // The sampler gave five: c's share is past the end and dropped, bad's holds
            // 3..5 and is re-dispatched as that.
            (5, 0, true, 4, 1),
            // Three: only a's share is used.
            (3, 0, true, 3, 0),
            // Another rotation: the three shares are dropped, three subsets sent anew, and
            // bad's (0..3 at rotation 1) re-dispatched.
            (8, 1, false, 7, 1),
        ] {
            let t = Scripted {
                calls: Mutex::new(vec![]),
                published: sampled as u32,
            };
            let deadline = Instant::now() + Duration::from_millis(400);
            let early = send_shares(&t, &replicas, "arm", 1, 8, 42, deadline, 0, POLICY);
            let v = verify(
                &t,
                &replicas,
                &live,
                "arm",
                1,
                &cands(sampled),
                deadline,
                rotation,
                POLICY,
                Some(early),
            )
            .await;
            let case = format!("{sampled} at rotation {rotation}: {v:?}");
            assert_eq!(v.early_shares_used, used, "{case}");
            assert_eq!(v.scored(), sampled, "{case}");
            for i in 0..sampled {
                assert_eq!(v.scores[i], Some(i as f32), "{case}");
            }
            assert_eq!(t.calls.lock().unwrap().len(), calls, "{case}");
            let redispatches = v.attempts.iter().filter(|a| a.redispatch).count();
            assert_eq!(redispatches, redispatched, "{case}");
        }
    }
}
