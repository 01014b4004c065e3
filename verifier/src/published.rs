//! The candidate sets samplers publish, kept for the score requests that name them.
//!
//! The coordinator sends each replica its share of a step's candidates when the step starts,
//! before they exist (`internal::PublishedShare`); the sampler publishes the set the moment it
//! has it, and the replica scores its share straight from that publication. Either may come
//! first, so sets are kept (the most recent [`PublishedSets::CAPACITY`]) and requests wait.
//!
//! A request waits on the blocking thread that will score its share, and zenoh's receiving
//! thread, which inserts the set, wakes that thread directly: waking an async task first, which
//! would then hand the scoring to a blocking thread, costs one more thread wake-up between the
//! sampler's publication and the scoring, and every replica of the step makes it at once.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

use verispace_common::internal::CandidateSet;

/// The most recent candidate sets, across robots.
pub struct PublishedSets {
    sets: Mutex<VecDeque<Arc<CandidateSet>>>,
    arrived: Condvar,
    /// Set on shutdown: no wait outlives the replica's serving.
    closed: AtomicBool,
}

impl PublishedSets {
    /// Sets kept: far more than the steps in flight at once, since a share waits at most one
    /// step deadline.
    pub const CAPACITY: usize = 64;

    pub fn new() -> Arc<Self> {
        Arc::new(PublishedSets {
            sets: Mutex::new(VecDeque::with_capacity(Self::CAPACITY)),
            arrived: Condvar::new(),
            closed: AtomicBool::new(false),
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
        self.arrived.notify_all();
    }

    /// Ends every wait, now and later, without a set: called on shutdown, so that no blocking
    /// thread holds the runtime's exit until its deadline.
    pub fn close(&self) {
        // Under the lock, so a wait between its lookup and its sleep still sees the flag.
        let _sets = self.sets.lock().expect("set lock");
        self.closed.store(true, Ordering::Relaxed);
        self.arrived.notify_all();
    }

    /// The set published for `robot`'s `step` under `tag`, waiting until `deadline` for it
    /// (or until [`PublishedSets::close`]).
    /// Blocks the calling thread: call it where the share will be scored.
    pub fn wait_blocking(
        &self,
        robot: &str,
        step: u64,
        tag: u64,
        deadline: Instant,
    ) -> Option<Arc<CandidateSet>> {
        let mut sets = self.sets.lock().expect("set lock");
        loop {
            if let Some(set) = sets
                .iter()
                .rev()
                .find(|s| s.step == step && s.tag == tag && s.robot == robot)
            {
                return Some(set.clone());
            }
            if self.closed.load(Ordering::Relaxed) {
                return None;
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            sets = self.arrived.wait_timeout(sets, left).expect("set lock").0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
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

    fn within(ms: u64) -> Instant {
        Instant::now() + Duration::from_millis(ms)
    }

    #[test]
    fn a_wait_finds_a_set_published_before_or_after_it() {
        let sets = PublishedSets::new();
        sets.insert(set("arm", 1, 7));
        assert!(sets.wait_blocking("arm", 1, 7, within(5000)).is_some());
        let later = {
            let sets = sets.clone();
            std::thread::spawn(move || sets.wait_blocking("arm", 2, 7, within(5000)))
        };
        std::thread::sleep(Duration::from_millis(20));
        sets.insert(set("arm", 2, 8));
        sets.insert(set("arm", 2, 7));
        assert_eq!(later.join().unwrap().map(|s| s.tag), Some(7));
    }

    #[test]
    fn a_wait_gives_up_and_old_sets_are_forgotten() {
        let sets = PublishedSets::new();
        let t = Instant::now();
        assert!(sets.wait_blocking("arm", 1, 7, within(20)).is_none());
        assert!(t.elapsed() >= Duration::from_millis(20));
        for step in 0..=PublishedSets::CAPACITY as u64 {
            sets.insert(set("arm", step, 7));
        }
        assert!(sets.wait_blocking("arm", 0, 7, within(20)).is_none());
        assert!(sets.wait_blocking("arm", 1, 7, within(20)).is_some());
        assert!(sets.wait_blocking("other", 1, 7, within(20)).is_none());
    }

    #[test]
    fn closing_ends_the_waits() {
        let sets = PublishedSets::new();
        let waiting = {
            let sets = sets.clone();
            std::thread::spawn(move || {
                let t = Instant::now();
                (sets.wait_blocking("arm", 1, 7, within(5000)), t.elapsed())
            })
        };
        std::thread::sleep(Duration::from_millis(20));
        sets.close();
        let (set, waited) = waiting.join().unwrap();
        assert!(set.is_none());
        assert!(waited < Duration::from_secs(2), "waited {waited:?}");
        assert!(sets.wait_blocking("arm", 1, 7, within(5000)).is_none());
    }
}
