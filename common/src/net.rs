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
