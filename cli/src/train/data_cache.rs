//! `verispace train --data-cache`: the preference data kept on disk, so that the variants and
//! recipes trained on one seed's candidates build it once.
//!
//! With costed labels building the data is most of a run (a simulated completion per
//! candidate: about 1 100 of the served recipe's 1 560 s), and the data depends only on the
//! options in [`DataKey`]: never on the variant, the model's options or the optimiser's. The
//! directory holds [`KEY_FILE`], the key as JSON, and [`EXAMPLES_FILE`], the examples in
//! bincode. A run whose key differs from the stored one is refused with the fields that
//! differ, rather than trained on data other than its options describe.

use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use verispace_sim::Task;

use super::{Example, Labels, TrainOptions};

/// The key's file in the cache directory.
pub const KEY_FILE: &str = "data.json";
/// The examples' file in the cache directory.
pub const EXAMPLES_FILE: &str = "examples.bin";

/// The layout of [`EXAMPLES_FILE`]: a cache of another layout is refused, as a differing key
/// is, since bincode cannot tell an old layout from a damaged file.
const FORMAT: u32 = 1;

/// Everything the preference data depends on: the data options of [`TrainOptions`] (the
/// same names) and digests of the checkpoints that sample and replay.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DataKey {
    pub format: u32,
    /// SHA-256 of the base policy's `config.json`, `tokenizer.json` and `model.safetensors`,
    /// so that a policy retrained at the same path is not mistaken for the old one.
    pub policy_sha256: String,
    pub tasks: Vec<Task>,
    pub episodes: usize,
    pub val_episodes: usize,
    pub stride: usize,
    pub candidates: usize,
    pub temperature: f32,
    pub augment: usize,
    pub label_dims: Vec<usize>,
    pub margin: f32,
    pub labels: Labels,
    pub policy_lead: usize,
    pub noise: f32,
    pub dagger_share: f32,
    pub dagger_temperature: f32,
    /// SHA-256 of the `--dagger-verifier` checkpoint, as `policy_sha256`.
    pub dagger_verifier_sha256: Option<String>,
    pub dagger_k: usize,
    pub seed: u64,
}

impl DataKey {
    /// The key of the data `options` builds.
    pub fn new(options: &TrainOptions) -> anyhow::Result<DataKey> {
        Ok(DataKey {
            format: FORMAT,
            policy_sha256: checkpoint_digest(&options.policy)?,
            tasks: options.tasks.clone(),
            episodes: options.episodes,
            val_episodes: options.val_episodes,
            stride: options.stride,
            candidates: options.candidates,
            temperature: options.temperature,
            augment: options.augment,
            label_dims: options.label_dims.clone(),
            margin: options.margin,
            labels: options.labels,
            policy_lead: options.policy_lead,
            noise: options.noise,
            dagger_share: options.dagger_share,
            dagger_temperature: options.dagger_temperature,
            dagger_verifier_sha256: options
                .dagger_verifier
                .as_deref()
                .map(checkpoint_digest)
                .transpose()?,
            dagger_k: options.dagger_k,
            seed: options.seed,
        })
    }

    /// `field: stored, here` for each field where `self` (the stored key) differs from
    /// `other`.
    fn differences(&self, other: &DataKey) -> Vec<String> {
        let (ours, theirs) = (
            serde_json::to_value(self).expect("a key always serialises"),
            serde_json::to_value(other).expect("a key always serialises"),
        );
        let (Some(ours), Some(theirs)) = (ours.as_object(), theirs.as_object()) else {
            unreachable!("a key serialises as an object")
        };
        ours.iter()
            .filter(|(field, value)| theirs.get(*field) != Some(*value))
            .map(|(field, value)| {
                format!(
                    "{field}: {value} there, {} here",
                    theirs.get(field).unwrap_or(&serde_json::Value::Null)
                )
            })
            .collect()
    }
}

/// SHA-256 over the files of a checkpoint that decide what it does, in a fixed order. Base
/// policies and verifiers both keep these three; a file that is absent is left out.
fn checkpoint_digest(dir: &Path) -> anyhow::Result<String> {
    let mut hasher = Sha256::new();
    for name in ["config.json", "tokenizer.json", "model.safetensors"] {
        let path = dir.join(name);
        if !path.exists() {
            continue;
        }
        hasher.update(name.as_bytes());
        let mut file =
            std::fs::File::open(&path).with_context(|| format!("reading {}", path.display()))?;
        std::io::copy(&mut file, &mut hasher)
            .with_context(|| format!("reading {}", path.display()))?;
    }
    Ok(hex::encode(hasher.finalize()))
}

/// The preference data of one run.
#[derive(Serialize, Deserialize)]
pub struct PreferenceData {
    pub train: Vec<Example>,
    pub val: Vec<Example>,
    /// Timesteps left out because every pair was a near-tie.
    pub tied: usize,
}

/// The data in `dir` if its key is `key`, `None` if `dir` holds none yet, and an error naming
/// the fields that differ if it holds another run's.
pub fn load(dir: &Path, key: &DataKey) -> anyhow::Result<Option<PreferenceData>> {
    let key_path = dir.join(KEY_FILE);
    if !key_path.exists() {
        return Ok(None);
    }
    let stored: DataKey = serde_json::from_str(
        &std::fs::read_to_string(&key_path)
            .with_context(|| format!("reading {}", key_path.display()))?,
    )
    .with_context(|| format!("reading {}", key_path.display()))?;
    let differences = stored.differences(key);
    anyhow::ensure!(
        differences.is_empty(),
        "--data-cache {} holds preference data built with other data options ({}): point \
         --data-cache at another directory, or delete this one to build it again",
        dir.display(),
        differences.join("; ")
    );
    let examples_path = dir.join(EXAMPLES_FILE);
    let file = std::fs::File::open(&examples_path)
        .with_context(|| format!("reading {}", examples_path.display()))?;
    let data = bincode::deserialize_from(BufReader::new(file))
        .with_context(|| format!("decoding {}", examples_path.display()))?;
    Ok(Some(data))
}

/// Writes `data` and its `key` into `dir`. The key is written last and each file through a
/// temporary one renamed into place, so that a run stopped part-way leaves no key beside
/// incomplete examples and the next run builds the data again.
pub fn store(dir: &Path, key: &DataKey, data: &PreferenceData) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write_into_place(&dir.join(EXAMPLES_FILE), |out| {
        Ok(bincode::serialize_into(out, data)?)
    })?;
    write_into_place(&dir.join(KEY_FILE), |out| {
        serde_json::to_writer_pretty(&mut *out, key)?;
        Ok(out.write_all(b"\n")?)
    })
}

/// Writes `path` through `contents` into a temporary file beside it, then renames it into
/// place, so that `path` is either absent or complete.
fn write_into_place(
    path: &Path,
    contents: impl FnOnce(&mut BufWriter<std::fs::File>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let partial = PathBuf::from(format!("{}.partial", path.display()));
    let mut out = BufWriter::new(
        std::fs::File::create(&partial)
            .with_context(|| format!("writing {}", partial.display()))?,
    );
    contents(&mut out)?;
    out.flush()?;
    std::fs::rename(&partial, path)
        .with_context(|| format!("renaming {} into place", partial.display()))
}
