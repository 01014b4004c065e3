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

/// Declares a queryable on `key` that answers every query in its own task, until the returned
/// handle is dropped: `handle` gets the payload and returns the reply, sent bincode-encoded
/// (see [`crate::internal`]), or an [`ErrorReply`](crate::internal::ErrorReply), sent as an
/// error reply. `what` names the requests in logs. Must be called within a tokio runtime,
/// which runs the tasks.
///
/// Queries are taken in zenoh's callback, which only starts the task: a channel between
/// zenoh's receiving thread and a serving loop would cost one more thread wake-up on the
/// critical path of every control step.
pub async fn answer_internal_queries<T, F, Fut>(
    session: &zenoh::Session,
    key: &str,
    what: &'static str,
    handle: F,
) -> zenoh::Result<zenoh::query::Queryable<()>>
where
    T: Serialize + Send + 'static,
    F: Fn(Vec<u8>) -> Fut + Send + Sync + 'static,
    Fut: std::future::Future<Output = Result<T, crate::internal::ErrorReply>> + Send + 'static,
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
            let work = handle(bytes);
            runtime.spawn(async move {
                let sent = match work.await {
                    Ok(reply) => {
                        query
                            .reply(query.key_expr().clone(), crate::internal::encode(&reply))
                            .express(true)
                            .await
                    }
                    Err(err) => {
                        tracing::warn!(kind = %err.kind, message = %err.message, "{what} request failed");
                        query.reply_err(crate::internal::encode(&err)).await
                    }
                };
                if let Err(e) = sent {
                    tracing::warn!(error = %e, "could not reply to a {what} request");
                }
            });
        })
        .await
}
