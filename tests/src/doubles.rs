//! Test doubles with known outputs, so tests can check the fabric's choices exactly.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use base64::Engine;
use futures::future::BoxFuture;
use futures::FutureExt;
use verispace_cli::bench::instruments::precise_wait;
use verispace_common::{Action, Observation};
use verispace_sampler::{Policy, PolicyError, Proposal};
use verispace_verifier::{Scored, Scorer, ScorerError};

/// The target the reference scorer prefers for a step: candidates nearer to it score higher.
pub fn target_for_step(step: u64) -> [f32; 3] {
    [0.004 * ((step % 7) as f32) - 0.012, 0.003, -0.002]
}

/// The reference score of `action` for observation `step`: minus the distance of its
/// translation to [`target_for_step`].
pub fn reference_score(step: u64, action: &Action) -> f32 {
    let t = target_for_step(step);
    -((action.0[0] - t[0]).powi(2) + (action.0[1] - t[1]).powi(2) + (action.0[2] - t[2]).powi(2))
        .sqrt()
}

/// A scorer test double: [`reference_score`] after fixed costs.
pub struct ReferenceScorer {
    pub scene_cost: Duration,
    pub per_candidate_cost: Duration,
}

impl Scorer for ReferenceScorer {
    type Scene = u64;

    fn encode_scene(&self, obs: &Observation) -> Result<u64, ScorerError> {
        precise_wait(self.scene_cost);
        Ok(obs.step)
    }

    fn score(&self, step: &u64, candidates: &[Action]) -> Result<Scored, ScorerError> {
        precise_wait(self.per_candidate_cost * candidates.len() as u32);
        Ok(Scored {
            scores: candidates
                .iter()
                .map(|a| reference_score(*step, a))
                .collect(),
            reasoning: None,
        })
    }
}

/// The `i`-th of a step's scripted candidates: distinct for every `i` (dy grows with `i`).
/// One in three closes the gripper, so a selection by the gripper's majority has a minority
/// to leave out.
pub fn scripted_candidate(step: u64, i: usize) -> Action {
    let phase = ((step as f32) * 0.37 + (i as f32) * 0.618).fract();
    Action([
        -0.02 + 0.04 * phase,
        0.0005 * i as f32,
        -0.01 + 0.02 * (1.0 - phase),
        0.0,
        0.0,
        0.0,
        if i % 3 == 1 { 0.0 } else { 1.0 },
    ])
}

/// A policy test double: [`scripted_candidate`]s after a fixed cost.
pub struct ScriptedPolicy {
    pub cost: Duration,
}

impl Policy for ScriptedPolicy {
    fn name(&self) -> &str {
        "scripted-test-double"
    }

    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        _t: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
        async move {
            let cost = self.cost;
            tokio::task::spawn_blocking(move || precise_wait(cost))
                .await
                .map_err(|e| PolicyError::Failed(e.to_string()))?;
            Ok(Proposal {
                candidates: (0..k).map(|i| scripted_candidate(obs.step, i)).collect(),
                skip_verification: false,
            })
        }
        .boxed()
    }
}

/// A fake OpenVLA REST server: checks the json_numpy request as OpenVLA's `deploy.py` would
/// read it and answers a json_numpy float32 action that differs per request.
pub struct FakeOpenVla {
    pub addr: SocketAddr,
    pub requests: Arc<AtomicUsize>,
}

impl FakeOpenVla {
    pub async fn start() -> FakeOpenVla {
        let requests = Arc::new(AtomicUsize::new(0));
        let counter = requests.clone();
        let app = axum::Router::new().route(
            "/act",
            axum::routing::post(move |body: axum::body::Bytes| {
                let counter = counter.clone();
                async move {
                    let n = counter.fetch_add(1, Ordering::SeqCst);
                    let reply = match check_openvla_request(&body) {
                        Ok(()) => {
                            let a: Vec<f32> = vec![
                                0.001 * (n % 13) as f32,
                                -0.002 * (n % 5) as f32,
                                0.001,
                                0.0,
                                0.0,
                                0.01 * (n % 3) as f32,
                                (n % 2) as f32,
                            ];
                            let raw: Vec<u8> = a.iter().flat_map(|v| v.to_le_bytes()).collect();
                            serde_json::json!({
                                "__numpy__": base64::engine::general_purpose::STANDARD.encode(raw),
                                "dtype": "<f4", "shape": [7]
                            })
                        }
                        // OpenVLA's server answers the bare string "error".
                        Err(_) => serde_json::json!("error"),
                    };
                    axum::Json(reply)
                }
            }),
        );
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        tokio::spawn(async move { axum::serve(listener, app).await.expect("fake openvla") });
        FakeOpenVla { addr, requests }
    }
}

fn check_openvla_request(body: &[u8]) -> Result<(), String> {
    let v: serde_json::Value = serde_json::from_slice(body).map_err(|e| e.to_string())?;
    let image = &v["image"];
    let shape: Vec<u64> = image["shape"]
        .as_array()
        .ok_or("no shape")?
        .iter()
        .filter_map(|x| x.as_u64())
        .collect();
    if shape.len() != 3 || shape[2] != 3 {
        return Err(format!("bad shape {shape:?}"));
    }
    if image["dtype"] != "|u1" {
        return Err("dtype".into());
    }
    let data = base64::engine::general_purpose::STANDARD
        .decode(image["__numpy__"].as_str().ok_or("no data")?)
        .map_err(|e| e.to_string())?;
    if data.len() as u64 != shape.iter().product::<u64>() {
        return Err("size".into());
    }
    if v["instruction"].as_str().unwrap_or("").is_empty() {
        return Err("instruction".into());
    }
    Ok(())
}
