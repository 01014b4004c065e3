//! Loading a process `Config`: serde defaults, then a TOML file, then environment variables,
//! then `--set key=value` overrides from the command line, each layer over the one before.
//!
//! Nested fields use dots on the command line (`--set zenoh.connect=["tcp/10.0.0.2:7447"]`)
//! and double underscores in the environment (`VERISPACE_COORDINATOR_ZENOH__MODE=client`).

use std::path::PathBuf;

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{de::DeserializeOwned, Serialize};

/// The command-line flags every VeriSpace binary accepts for its configuration.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ConfigArgs {
    /// A TOML configuration file (see `deploy/` for commented examples).
    #[arg(long, short = 'c', value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Override one configuration field, e.g. `--set step_deadline_ms=300`; repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

/// Why a configuration could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("override {0:?} is not of the form KEY=VALUE")]
    Override(String),
    #[error("configuration file {path} does not exist")]
    MissingFile { path: PathBuf },
    #[error("invalid configuration: {0}")]
    Invalid(#[from] Box<figment::Error>),
}

/// Builds a `C` from its defaults, `args.config`, variables starting with `env_prefix`, and
/// `args.overrides`, in that order of precedence (last wins). Unknown fields are an error
/// when `C` denies them.
pub fn load<C>(args: &ConfigArgs, env_prefix: &str) -> Result<C, ConfigError>
where
    C: Serialize + DeserializeOwned + Default,
{
    let mut fig = Figment::from(Serialized::defaults(C::default()));
    if let Some(path) = &args.config {
        if !path.exists() {
            return Err(ConfigError::MissingFile { path: path.clone() });
        }
        fig = fig.merge(Toml::file_exact(path));
    }
    fig = fig.merge(Env::prefixed(env_prefix).split("__"));
    for o in &args.overrides {
        let (key, value) = o
            .split_once('=')
            .ok_or_else(|| ConfigError::Override(o.clone()))?;
        let value: figment::value::Value = value
            .parse()
            .expect("parsing a figment value is infallible");
        fig = fig.merge((key.trim().to_string(), value));
    }
    fig.extract().map_err(|e| ConfigError::Invalid(Box::new(e)))
}

/// Renders a configuration as TOML, for `--print-config`.
pub fn to_toml<C: Serialize>(config: &C) -> String {
    toml::to_string_pretty(config).unwrap_or_else(|e| format!("# cannot render as TOML: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        mode: String,
        connect: Vec<String>,
    }
    impl Default for Inner {
        fn default() -> Self {
            Inner {
                mode: "peer".into(),
                connect: vec![],
            }
        }
    }
    #[derive(Debug, Default, Serialize, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Demo {
        deadline_ms: u64,
        name: String,
        inner: Inner,
    }

    #[test]
    fn layers_apply_in_order_and_unknown_fields_are_refused() {
        let dir = std::env::temp_dir().join(format!("verispace-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("demo.toml");
        std::fs::write(
            &file,
            "deadline_ms = 300\nname = \"from-file\"\n[inner]\nmode = \"client\"\n",
        )
        .unwrap();
        let args = ConfigArgs {
            config: Some(file.clone()),
            overrides: vec![
                "name=cli".into(),
                "inner.connect=[\"tcp/127.0.0.1:7447\"]".into(),
            ],
            print_config: false,
        };
        let c: Demo = load(&args, "VERISPACE_CONFIG_TEST_UNSET_").unwrap();
        assert_eq!(c.deadline_ms, 300);
        assert_eq!(c.name, "cli");
        assert_eq!(c.inner.mode, "client");
        assert_eq!(c.inner.connect, vec!["tcp/127.0.0.1:7447".to_string()]);

        let bad = ConfigArgs {
            config: None,
            overrides: vec!["nope=1".into()],
            print_config: false,
        };
        let err = load::<Demo>(&bad, "VERISPACE_CONFIG_TEST_UNSET_")
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope"), "{err}");
        let missing = ConfigArgs {
            config: Some(dir.join("absent.toml")),
            ..Default::default()
        };
        assert!(matches!(
            load::<Demo>(&missing, "X_"),
            Err(ConfigError::MissingFile { .. })
        ));
    }
}
