//! Opening the zenoh session every process uses.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// How a process joins the zenoh network. The file is the JSON5 format `zenohd` reads; the
/// other fields override it, so a deployment can share one file and vary endpoints per host.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohSettings {
    /// A zenoh JSON5 configuration file. Unset: zenoh's defaults (peer mode).
    pub config_file: Option<PathBuf>,
    /// `"peer"`, `"client"` or `"router"`, overriding the file.
    pub mode: Option<String>,
    /// Endpoints to connect to, e.g. `["tcp/10.0.0.2:7447"]`, overriding the file when set.
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `["tcp/0.0.0.0:0"]`, overriding the file when set.
    pub listen: Vec<String>,
    /// Whether to scout for peers by UDP multicast, overriding the file when set. Turn it off
    /// on shared networks and in tests.
    pub multicast_scouting: Option<bool>,
}

/// Why the zenoh session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("zenoh configuration {path}: {message}")]
    ConfigFile { path: PathBuf, message: String },
    #[error("zenoh setting `{key}`: {message}")]
    Setting { key: &'static str, message: String },
    #[error("opening the zenoh session: {0}")]
    Open(String),
}

impl ZenohSettings {
    /// The zenoh `Config` these settings describe.
    pub fn to_config(&self) -> Result<zenoh::Config, NetError> {
        let mut c = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| NetError::ConfigFile {
                path: path.clone(),
                message: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        let mut set = |key: &'static str, json: String| {
            c.insert_json5(key, &json).map_err(|e| NetError::Setting {
                key,
                message: e.to_string(),
            })
        };
        if let Some(mode) = &self.mode {
            set("mode", serde_json::to_string(mode).expect("string"))?;
        }
        if !self.connect.is_empty() {
            set(
                "connect/endpoints",
                serde_json::to_string(&self.connect).expect("strings"),
            )?;
        }
        if !self.listen.is_empty() {
            set(
                "listen/endpoints",
                serde_json::to_string(&self.listen).expect("strings"),
            )?;
        }
        if let Some(on) = self.multicast_scouting {
            set("scouting/multicast/enabled", on.to_string())?;
        }
        Ok(c)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session, NetError> {
        let config = self.to_config()?;
        zenoh::open(config)
            .await
            .map_err(|e| NetError::Open(e.to_string()))
    }
}

/// The reply to one query, sent from whichever thread finishes the work: sending only queues
/// the message for zenoh's transmission, so it needs no async context. Dropping a responder
/// unsent finalises the query without a reply, which the querier sees as the replier gone.
pub struct Responder {
    query: zenoh::query::Query,
    what: &'static str,
}

impl Responder {
    /// Sends `result`: the reply bincode-encoded (see [`crate::internal`]), or the
    /// [`ErrorReply`](crate::internal::ErrorReply) as an error reply.
    pub fn send<T: Serialize>(self, result: Result<T, crate::internal::ErrorReply>) {
        use zenoh::Wait;
        let what = self.what;
        let sent = match result {
            Ok(reply) => self
                .query
                .reply(
                    self.query.key_expr().clone(),
                    crate::internal::encode(&reply),
                )
                .express(true)
                .wait(),
            Err(err) => {
                tracing::warn!(kind = %err.kind, message = %err.message, "{what} request failed");
                self.query.reply_err(crate::internal::encode(&err)).wait()
            }
        };
        if let Err(e) = sent {
            tracing::warn!(error = %e, "could not reply to a {what} request");
        }
    }
}

/// Declares a queryable on `key` that answers every query in its own task, until the returned
/// handle is dropped: `handle` gets the payload and the query's [`Responder`], and returns the
/// task. `what` names the requests in logs. Must be called within a tokio runtime, which runs
/// the tasks.
///
/// Queries are taken in zenoh's callback, which only starts the task: a channel between
/// zenoh's receiving thread and a serving loop would cost one more thread wake-up on the
/// critical path of every control step. For the same reason the task may hand the responder to
/// the thread that computes the reply instead of waiting for that thread.
pub async fn answer_internal_queries<F, Fut>(
    session: &zenoh::Session,
    key: &str,
    what: &'static str,
    handle: F,
) -> zenoh::Result<zenoh::query::Queryable<()>>
where
    F: Fn(Vec<u8>, Responder) -> Fut + Send + Sync + 'static,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let runtime = tokio::runtime::Handle::current();
    session
        .declare_queryable(key)
        .complete(true)
        .callback(move |query| {
            let bytes = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            runtime.spawn(handle(bytes, Responder { query, what }));
        })
        .await
}
