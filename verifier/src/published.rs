//! The candidate sets samplers publish, kept for the score requests that name them.
//!
//! The coordinator sends each replica its share of a step's candidates when the step starts,
//! before they exist (`internal::PublishedShare`); the sampler publishes the set the moment it
//! has it, and the replica scores its share straight from that publication. Either may come
//! first, so sets are kept (the most recent [`PublishedSets::CAPACITY`]) and requests wait.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::Notify;
use verispace_common::internal::CandidateSet;

/// The most recent candidate sets, across robots.
pub struct PublishedSets {
    sets: Mutex<VecDeque<Arc<CandidateSet>>>,
    arrived: Notify,
}

impl PublishedSets {
    /// Sets kept: far more than the steps in flight at once, since a share waits at most one
    /// step deadline.
    pub const CAPACITY: usize = 64;

    pub fn new() -> Arc<Self> {
        Arc::new(PublishedSets {
            sets: Mutex::new(VecDeque::with_capacity(Self::CAPACITY)),
            arrived: Notify::new(),
        })
    }

    /// Keeps `set`, forgetting the oldest beyond capacity, and wakes the requests waiting.
    pub fn insert(&self, set: CandidateSet) {
        let mut sets = self.sets.lock().expect("set lock");
        if sets.len() == Self::CAPACITY {
            sets.pop_front();
        }
        sets.push_back(Arc::new(set));
        drop(sets);
        self.arrived.notify_waiters();
    }

    fn find(&self, robot: &str, step: u64, tag: u64) -> Option<Arc<CandidateSet>> {
        self.sets
            .lock()
            .expect("set lock")
            .iter()
            .rev()
            .find(|s| s.step == step && s.tag == tag && s.robot == robot)
            .cloned()
    }

    /// The set published for `robot`'s `step` under `tag`, waiting up to `wait` for it.
    pub async fn wait(
        &self,
        robot: &str,
        step: u64,
        tag: u64,
        wait: Duration,
    ) -> Option<Arc<CandidateSet>> {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            // Registered before looking, so a set inserted in between still wakes this wait.
            let notified = self.arrived.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if let Some(set) = self.find(robot, step, tag) {
                return Some(set);
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use verispace_common::Action;

    fn set(robot: &str, step: u64, tag: u64) -> CandidateSet {
        CandidateSet {
            robot: robot.into(),
            step,
            tag,
            candidates: vec![Action::hold(1.0)],
            skip_verification: false,
        }
    }

    #[tokio::test]
    async fn a_wait_finds_a_set_published_before_or_after_it() {
        let sets = PublishedSets::new();
        sets.insert(set("arm", 1, 7));
        let long = Duration::from_secs(5);
        assert!(sets.wait("arm", 1, 7, long).await.is_some());
        let later = {
            let sets = sets.clone();
            tokio::spawn(async move { sets.wait("arm", 2, 7, long).await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        sets.insert(set("arm", 2, 8));
        sets.insert(set("arm", 2, 7));
        assert_eq!(later.await.unwrap().map(|s| s.tag), Some(7));
    }

    #[tokio::test]
    async fn a_wait_gives_up_and_old_sets_are_forgotten() {
        let sets = PublishedSets::new();
        let short = Duration::from_millis(20);
        assert!(sets.wait("arm", 1, 7, short).await.is_none());
        for step in 0..=PublishedSets::CAPACITY as u64 {
            sets.insert(set("arm", step, 7));
        }
        assert!(sets.wait("arm", 0, 7, short).await.is_none());
        assert!(sets.wait("arm", 1, 7, short).await.is_some());
        assert!(sets.wait("other", 1, 7, short).await.is_none());
    }
}
