//! The project's own base policy ([`verispace_nn::policy::BasePolicy`]) served in-process: `k`
//! samples at the requested temperature from one shared prefix.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use candle_core::Device;
use futures::future::BoxFuture;
use futures::FutureExt;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use verispace_common::Observation;
use verispace_nn::policy::{self, BasePolicy};

use crate::policy::{Policy, PolicyError, Proposal};

/// The served base policy, which `deploy/reproduce-policy.sh` trains from nothing: the
/// default of this backend and of every `verispace` subcommand that runs a policy.
pub const DEFAULT_CHECKPOINT: &str = "models/policy-from-scratch";

/// Settings of the native backend.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NativeConfig {
    /// A policy checkpoint directory (what `verispace train-policy` writes).
    pub checkpoint: PathBuf,
    /// Seed of the sampling stream.
    pub seed: u64,
}

impl Default for NativeConfig {
    fn default() -> Self {
        NativeConfig {
            checkpoint: DEFAULT_CHECKPOINT.into(),
            seed: 0,
        }
    }
}

/// The base policy, on the CPU.
pub struct NativePolicy {
    model: Arc<BasePolicy>,
    rng: Arc<Mutex<StdRng>>,
}

impl NativePolicy {
    /// Loads the checkpoint `config` names.
    pub fn new(config: &NativeConfig) -> Result<Self, PolicyError> {
        let model = policy::load_checkpoint(&config.checkpoint, &Device::Cpu)
            .map_err(|e| PolicyError::Failed(e.to_string()))?;
        Ok(NativePolicy {
            model: Arc::new(model),
            rng: Arc::new(Mutex::new(StdRng::seed_from_u64(config.seed))),
        })
    }
}

impl Policy for NativePolicy {
    fn name(&self) -> &str {
        "native"
    }

    fn propose<'a>(
        &'a self,
        obs: &'a Observation,
        k: usize,
        temperature: f32,
    ) -> BoxFuture<'a, Result<Proposal, PolicyError>> {
        let model = self.model.clone();
        let rng = self.rng.clone();
        let camera = &obs.camera;
        let (rgb, width, height) = (
            camera.rgb.clone(),
            camera.width as usize,
            camera.height as usize,
        );
        let instruction = obs.instruction.clone();
        async move {
            // The model runs on the CPU for tens of milliseconds: keep it off the async workers.
            let candidates = tokio::task::spawn_blocking(move || {
                let input = model.input(&rgb, width, height, &instruction)?;
                let mut rng = rng.lock().expect("sampling stream");
                model.sample(&input, k, temperature, &mut *rng)
            })
            .await
            .map_err(|e| PolicyError::Failed(format!("policy task: {e}")))?
            .map_err(|e| PolicyError::Failed(e.to_string()))?;
            Ok(Proposal {
                candidates,
                skip_verification: false,
            })
        }
        .boxed()
    }
}
