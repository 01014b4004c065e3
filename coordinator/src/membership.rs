//! Which samplers and replicas are alive, from their liveliness tokens.
//!
//! Liveliness tells who has joined and who has left cleanly or lost its link; it does not
//! tell within a control step that a replica hung, so the dispatcher also treats a timeout or
//! an error as a failure of that replica for the rest of the step.

use std::collections::BTreeSet;
use std::sync::{Arc, RwLock};

use prometheus::IntGauge;
use tokio_util::sync::CancellationToken;
use zenoh::sample::SampleKind;

use verispace_common::keys;

/// A live set of ids, kept current by a liveliness subscription.
#[derive(Clone)]
pub struct LiveSet {
    ids: Arc<RwLock<BTreeSet<String>>>,
}

impl LiveSet {
    /// Subscribes to `pattern` (with history, so members that joined earlier are seen) and
    /// keeps the set and `gauge` current until `shutdown`. `on_change(id, joined)` runs for
    /// every member that joins or leaves.
    pub async fn track(
        session: &zenoh::Session,
        pattern: &'static str,
        gauge: IntGauge,
        on_change: impl Fn(&str, bool) + Send + 'static,
        shutdown: CancellationToken,
    ) -> Result<Self, zenoh::Error> {
        let ids = Arc::new(RwLock::new(BTreeSet::new()));
        let sub = session
            .liveliness()
            .declare_subscriber(pattern)
            .history(true)
            .await?;
        let set = ids.clone();
        tokio::spawn(async move {
            loop {
                let sample = tokio::select! {
                    _ = shutdown.cancelled() => return,
                    s = sub.recv_async() => match s { Ok(s) => s, Err(_) => return },
                };
                let Some(id) = keys::id_of_alive(sample.key_expr().as_str()) else {
                    continue;
                };
                let mut ids = set.write().expect("live set lock");
                match sample.kind() {
                    SampleKind::Put => {
                        if ids.insert(id.to_string()) {
                            on_change(id, true);
                            tracing::info!(id, pattern, "joined");
                        }
                    }
                    SampleKind::Delete => {
                        if ids.remove(id) {
                            on_change(id, false);
                            tracing::warn!(id, pattern, "left");
                        }
                    }
                }
                gauge.set(ids.len() as i64);
            }
        });
        Ok(LiveSet { ids })
    }

    /// The members now, in id order.
    pub fn snapshot(&self) -> Vec<String> {
        self.ids
            .read()
            .expect("live set lock")
            .iter()
            .cloned()
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.read().expect("live set lock").is_empty()
    }

    pub fn contains(&self, id: &str) -> bool {
        self.ids.read().expect("live set lock").contains(id)
    }
}
