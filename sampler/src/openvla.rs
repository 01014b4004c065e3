//! A running OpenVLA deployment as a policy: `POST /act` with a json_numpy body.
//!
//! OpenVLA's reference server (`vla-scripts/deploy.py`) takes
//! `{"image": <uint8 HxWx3 array>, "instruction": str, "unnorm_key": optional str}`, with arrays
//! encoded by json_numpy as `{"__numpy__": <base64 of the raw bytes>, "dtype": "|u1", "shape":
//! [H, W, 3]}`, and answers the unnormalised 7-D action the same way (or the JSON string
//! `"error"`). It decodes greedily and one request at a time, so `k` candidates are `k`
//! requests, sent concurrently up to `max_concurrent`. The body also carries `temperature`;
//! the reference server ignores unknown keys, and servers patched for sampling read it.

use std::time::Duration;

use base64::Engine;
use futures::future::BoxFuture;
use futures::{FutureExt, StreamExt};
use serde::{Deserialize, Serialize};
use verispace_common::{action::ACTION_DIM, Action, Observation};

use crate::policy::{Policy, PolicyError, Proposal};

/// Settings of the OpenVLA REST backend.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenVlaConfig {
    /// Base URL of the server; `/act` is appended.
    pub url: String,
    /// Dataset statistics key for un-normalisation, e.g. `"bridge_orig"`; omitted when unset.
    pub unnorm_key: Option<String>,
    /// Time allowed for one request, in milliseconds.
    pub timeout_ms: u64,
    /// Most requests in flight at once for one proposal.
    pub max_concurrent: usize,
}

impl Default for OpenVlaConfig {
    fn default() -> Self {
        OpenVlaConfig {
            url: "http://127.0.0.1:8000".into(),
            unnorm_key: None,
            timeout_ms: 5000,
            max_concurrent: 4,
        }
    }
}

/// The OpenVLA REST client.
pub struct OpenVla {
    config: OpenVlaConfig,
    act_url: String,
    http: reqwest::Client,
}

impl OpenVla {
    pub fn new(config: OpenVlaConfig) -> Result<Self, PolicyError> {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_millis(config.timeout_ms))
            .build()
            .map_err(|e| PolicyError::Failed(format!("building the HTTP client: {e}")))?;
        let act_url = format!("{}/act", config.url.trim_end_matches('/'));
        Ok(OpenVla {
            config,
            act_url,
            http,
        })
    }

    async fn act_once(&self, body: &serde_json::Value) -> Result<Action, PolicyError> {
        let remote = |message: String| PolicyError::Remote {
            url: self.act_url.clone(),
            message,
        };
        let resp = self
            .http
            .post(&self.act_url)
            .json(body)
            .send()
            .await
            .map_err(|e| remote(e.to_string()))?;
        let status = resp.status();
        let value: serde_json::Value = resp
            .json()
            .await
            .map_err(|e| remote(format!("HTTP {status}: {e}")))?;
        if !status.is_success() {
            return Err(remote(format!("HTTP {status}: {value}")));
        }
        parse_action(&value)
    }
}

/// Encodes an RGB image as json_numpy does.
pub fn json_numpy_image(rgb: &[u8], height: u32, width: u32) -> serde_json::Value {
    serde_json::json!({
        "__numpy__": base64::engine::general_purpose::STANDARD.encode(rgb),
        "dtype": "|u1",
        "shape": [height, width, 3],
    })
}

/// Reads a 7-D action from a json_numpy array (`<f4`, `<f8`) or a plain JSON list.
pub fn parse_action(value: &serde_json::Value) -> Result<Action, PolicyError> {
    let bad = |m: String| PolicyError::InvalidAction(m);
    let values: Vec<f32> = match value {
        serde_json::Value::String(s) => return Err(bad(format!("server answered {s:?}"))),
        serde_json::Value::Array(items) => items
            .iter()
            .map(|v| {
                v.as_f64()
                    .map(|x| x as f32)
                    .ok_or_else(|| bad(format!("non-numeric element {v}")))
            })
            .collect::<Result<_, _>>()?,
        serde_json::Value::Object(map) if map.contains_key("__numpy__") => {
            let data = map["__numpy__"]
                .as_str()
                .ok_or_else(|| bad("`__numpy__` is not a string".into()))?;
            let raw = base64::engine::general_purpose::STANDARD
                .decode(data)
                .map_err(|e| bad(format!("`__numpy__` is not base64: {e}")))?;
            match map.get("dtype").and_then(|d| d.as_str()) {
                Some("<f4") | Some("float32") => raw
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
                Some("<f8") | Some("float64") => raw
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
                    .collect(),
                other => {
                    return Err(bad(format!(
                        "unsupported dtype {other:?}; expected <f4 or <f8"
                    )))
                }
            }
        }
        other => return Err(bad(format!("expected an array, got {other}"))),
    };
    let arr: [f32; ACTION_DIM] = values.as_slice().try_into().map_err(|_| {
        bad(format!(
            "expected {ACTION_DIM} values, got {}",
            values.len()
        ))
    })?;
    let action = Action(arr);
    if !action.is_finite() {
        return Err(bad(format!("non-finite action {arr:?}")));
    }
    Ok(action)
}

impl Policy for OpenVla {
    fn name(&self) -> &str {
        "openvla"
    }

    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        temperature: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
        async move {
            let mut body = serde_json::json!({
                "image": json_numpy_image(&obs.camera.rgb, obs.camera.height, obs.camera.width),
                "instruction": obs.instruction,
                "temperature": temperature,
            });
            if let Some(key) = &self.config.unnorm_key {
                body["unnorm_key"] = serde_json::Value::String(key.clone());
            }
            let body = &body;
            let results: Vec<Result<Action, PolicyError>> = futures::stream::iter(0..k)
                .map(|_| self.act_once(body))
                .buffered(self.config.max_concurrent.max(1))
                .collect()
                .await;
            let candidates = results.into_iter().collect::<Result<Vec<_>, _>>()?;
            Ok(Proposal {
                candidates,
                skip_verification: false,
            })
        }
        .boxed()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_json_numpy_and_plain_actions() {
        let raw: Vec<u8> = (0..7)
            .flat_map(|i| (i as f32 * 0.5).to_le_bytes())
            .collect();
        let v = serde_json::json!({
            "__numpy__": base64::engine::general_purpose::STANDARD.encode(&raw),
            "dtype": "<f4", "shape": [7]
        });
        assert_eq!(
            parse_action(&v).unwrap().0,
            [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
        );
        let plain = serde_json::json!([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(parse_action(&plain).unwrap().0[6], 1.0);
        assert!(parse_action(&serde_json::json!("error")).is_err());
        assert!(parse_action(&serde_json::json!([1.0, 2.0]))
            .unwrap_err()
            .to_string()
            .contains("expected 7"));
    }

    #[test]
    fn image_is_encoded_as_json_numpy_uint8() {
        let v = json_numpy_image(&[1, 2, 3, 4, 5, 6], 1, 2);
        assert_eq!(v["dtype"], "|u1");
        assert_eq!(v["shape"], serde_json::json!([1, 2, 3]));
        assert_eq!(v["__numpy__"], "AQIDBAUG");
    }
}
