//! Writing demonstrations into a new file.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::VarLenUnicode;
use hdf5::{File, Group, H5Type, Location};
use ndarray::{ArrayView, IxDyn};

use crate::error::hdf5_error;
use crate::layout::*;
use crate::{DatasetError, Demo, ACTION_DIM};

/// Writes demonstrations, one [`Writer::add`] each, into a new file in the layout of the crate
/// documentation.
///
/// [`Writer::finish`] completes the file; a writer dropped without it leaves a file whose
/// `/data` lacks the `total` and `problem_info` attributes.
///
/// HDF5 locks the file while it is open and does not open it close-on-exec: a child process
/// started meanwhile inherits the lock, and the file cannot be opened again until that child
/// exits.
pub struct Writer {
    path: PathBuf,
    file: File,
    data: Group,
    demos: usize,
    total: u64,
    instructions: Instructions,
}

/// What the instructions of the demonstrations written so far have in common.
enum Instructions {
    /// No demonstration was written yet.
    None,
    /// Every demonstration has this instruction.
    Shared(String),
    /// The demonstrations disagree.
    Mixed,
}

/// How a dataset is stored.
#[derive(Clone, Copy)]
enum Storage {
    /// Contiguous and uncompressed.
    Plain,
    /// One step per chunk, deflated, after the shuffle filter if `shuffle`.
    Frames { shuffle: bool },
}

impl Writer {
    /// Creates the file at `path`, truncating an existing one and creating missing parent
    /// directories, and stores `env_args` as JSON in the `env_args` attribute of `/data`.
    ///
    /// # Errors
    ///
    /// [`DatasetError::Io`] if a parent directory cannot be created, [`DatasetError::Hdf5`] if
    /// the file cannot be created.
    pub fn create(path: &Path, env_args: &serde_json::Value) -> Result<Writer, DatasetError> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|source| DatasetError::Io {
                path: parent.to_path_buf(),
                source,
            })?;
        }
        let err = |object: &str| hdf5_error(path, object);
        let file = File::create(path).map_err(err("/"))?;
        let data = file.create_group(DATA).map_err(err(&format!("/{DATA}")))?;
        write_str_attr(&data, ENV_ARGS, &env_args.to_string())
            .map_err(err(&format!("/{DATA}@{ENV_ARGS}")))?;
        Ok(Writer {
            path: path.to_path_buf(),
            file,
            data,
            demos: 0,
            total: 0,
            instructions: Instructions::None,
        })
    }

    /// Writes `demo` as the next group `demo_<k>`, counting from 0, and returns its name.
    ///
    /// The demonstration is validated first; a demonstration that fails to write is removed
    /// again, so the file keeps only complete ones.
    ///
    /// # Errors
    ///
    /// [`DatasetError::Shape`] if `demo` fails [`Demo::validate`], has no steps or empty
    /// frames, or holds an object index beyond `i32`; [`DatasetError::Hdf5`] if writing fails.
    pub fn add(&mut self, demo: &Demo) -> Result<String, DatasetError> {
        demo.validate()?;
        check_writable(demo)?;
        let name = format!("{DEMO_PREFIX}{}", self.demos);
        let group_path = format!("/{DATA}/{name}");
        let group = self
            .data
            .create_group(&name)
            .map_err(hdf5_error(&self.path, &group_path))?;
        if let Err(err) = write_demo(&self.path, &group_path, &group, demo) {
            drop(group);
            // Best effort: the error that made the demonstration incomplete is what matters.
            let _ = self.data.unlink(&name);
            return Err(err);
        }
        self.demos += 1;
        self.total += demo.len() as u64;
        self.instructions = match std::mem::replace(&mut self.instructions, Instructions::Mixed) {
            Instructions::None => Instructions::Shared(demo.instruction.clone()),
            Instructions::Shared(s) if s == demo.instruction => Instructions::Shared(s),
            _ => Instructions::Mixed,
        };
        Ok(name)
    }

    /// Writes the `total` attribute of `/data`, and `problem_info` when every demonstration has
    /// the same instruction, closes the file and returns its path.
    ///
    /// # Errors
    ///
    /// [`DatasetError::Hdf5`] if an attribute cannot be written or the file cannot be closed.
    pub fn finish(self) -> Result<PathBuf, DatasetError> {
        let Writer {
            path,
            file,
            data,
            total,
            instructions,
            ..
        } = self;
        let err = |attr: &str| hdf5_error(&path, &format!("/{DATA}@{attr}"));
        write_scalar_attr(&data, TOTAL, total).map_err(err(TOTAL))?;
        if let Instructions::Shared(instruction) = instructions {
            let info = serde_json::json!({ LANGUAGE_INSTRUCTION: instruction });
            write_str_attr(&data, PROBLEM_INFO, &info.to_string()).map_err(err(PROBLEM_INFO))?;
        }
        drop(data);
        file.close().map_err(hdf5_error(&path, "/"))?;
        Ok(path)
    }
}

/// Refuses what the layout cannot store: no steps (no last step to mark done), empty frames
/// (no chunk shape) and held indices beyond `i32`.
fn check_writable(demo: &Demo) -> Result<(), DatasetError> {
    let shape = |field: &str, expected: &str, found: String| DatasetError::Shape {
        field: field.into(),
        expected: expected.into(),
        found,
    };
    if demo.is_empty() {
        return Err(shape("actions", "at least one step", "none".into()));
    }
    if demo.width == 0 || demo.height == 0 {
        let found = format!("{}x{} frames", demo.height, demo.width);
        return Err(shape("rgb", "frames of at least 1x1 pixels", found));
    }
    if let Some(held) = &demo.held {
        if let Some((t, i)) = held
            .iter()
            .enumerate()
            .find_map(|(t, i)| i.filter(|&i| i > i32::MAX as usize).map(|i| (t, i)))
        {
            return Err(shape(
                &format!("held[{t}]"),
                "an index that fits i32",
                format!("index {i}"),
            ));
        }
    }
    Ok(())
}

/// Writes the attributes and datasets of `demo` into its new `group` at `group_path`.
fn write_demo(
    path: &Path,
    group_path: &str,
    group: &Group,
    demo: &Demo,
) -> Result<(), DatasetError> {
    let n = demo.len();
    let (h, w) = (demo.height, demo.width);
    let err = |object: &str| hdf5_error(path, &format!("{group_path}/{object}"));
    let attr_err = |attr: &str| hdf5_error(path, &format!("{group_path}@{attr}"));

    write_scalar_attr(group, NUM_SAMPLES, n as u64).map_err(attr_err(NUM_SAMPLES))?;
    write_str_attr(group, INSTRUCTION, &demo.instruction).map_err(attr_err(INSTRUCTION))?;
    write_str_attr(group, META, &demo.meta.to_string()).map_err(attr_err(META))?;

    write_array(
        group,
        ACTIONS,
        &[n, ACTION_DIM],
        demo.actions.as_flattened(),
        Storage::Plain,
    )
    .map_err(err(ACTIONS))?;
    let mut dones = vec![0u8; n];
    dones[n - 1] = 1;
    write_array(group, DONES, &[n], &dones, Storage::Plain).map_err(err(DONES))?;
    let mut rewards = vec![0f32; n];
    if demo.meta.get("success") == Some(&serde_json::Value::Bool(true)) {
        rewards[n - 1] = 1.0;
    }
    write_array(group, REWARDS, &[n], &rewards, Storage::Plain).map_err(err(REWARDS))?;

    let obs = group.create_group(OBS).map_err(err(OBS))?;
    let obs_err = |name: &str| err(&format!("{OBS}/{name}"));
    let frames = Storage::Frames { shuffle: false };
    write_array(&obs, RGB, &[n, h, w, 3], &demo.rgb, frames).map_err(obs_err(RGB))?;
    if let Some(depth) = &demo.depth {
        let frames = Storage::Frames { shuffle: true };
        write_array(&obs, DEPTH, &[n, h, w], depth, frames).map_err(obs_err(DEPTH))?;
    }
    let plain = Storage::Plain;
    if let Some(v) = &demo.ee_pos {
        write_array(&obs, EE_POS, &[n, 3], v.as_flattened(), plain).map_err(obs_err(EE_POS))?;
    }
    if let Some(v) = &demo.ee_quat {
        write_array(&obs, EE_QUAT, &[n, 4], v.as_flattened(), plain).map_err(obs_err(EE_QUAT))?;
    }
    if let Some(v) = &demo.gripper {
        write_array(&obs, GRIPPER, &[n], v, plain).map_err(obs_err(GRIPPER))?;
    }
    if let Some(v) = &demo.intrinsics {
        write_array(&obs, INTRINSICS, &[n, 4], v.as_flattened(), plain)
            .map_err(obs_err(INTRINSICS))?;
    }
    if let Some(v) = &demo.extrinsics {
        write_array(&obs, EXTRINSICS, &[n, 4, 4], v.as_flattened(), plain)
            .map_err(obs_err(EXTRINSICS))?;
    }

    if demo.object_poses.is_none() && demo.held.is_none() {
        return Ok(());
    }
    let privileged = group.create_group(PRIVILEGED).map_err(err(PRIVILEGED))?;
    let priv_err = |name: &str| err(&format!("{PRIVILEGED}/{name}"));
    if let Some(poses) = &demo.object_poses {
        let m = demo.object_names.len();
        let flat: Vec<f32> = poses
            .iter()
            .flat_map(|row| row.as_flattened())
            .copied()
            .collect();
        let dataset = write_array(&privileged, OBJECT_POSES, &[n, m, 7], &flat, plain)
            .map_err(priv_err(OBJECT_POSES))?;
        let names = serde_json::Value::from(demo.object_names.clone()).to_string();
        write_str_attr(&dataset, NAMES, &names).map_err(hdf5_error(
            path,
            &format!("{group_path}/{PRIVILEGED}/{OBJECT_POSES}@{NAMES}"),
        ))?;
    }
    if let Some(held) = &demo.held {
        // check_writable made sure every index fits.
        let held: Vec<i32> = held.iter().map(|i| i.map_or(-1, |i| i as i32)).collect();
        write_array(&privileged, HELD, &[n], &held, plain).map_err(priv_err(HELD))?;
    }
    Ok(())
}

/// Creates the dataset `name` in `group` holding `data` in the row-major `shape`.
fn write_array<T: H5Type>(
    group: &Group,
    name: &str,
    shape: &[usize],
    data: &[T],
    storage: Storage,
) -> hdf5::Result<hdf5::Dataset> {
    let view = ArrayView::from_shape(IxDyn(shape), data)?;
    let mut builder = group.new_dataset_builder();
    if let Storage::Frames { shuffle } = storage {
        let mut chunk = shape.to_vec();
        chunk[0] = 1;
        builder = builder.chunk(chunk);
        if shuffle {
            builder = builder.shuffle();
        }
        builder = builder.deflate(DEFLATE_LEVEL);
    }
    builder.with_data(view).create(name)
}

/// Stores `value` as the scalar variable-length UTF-8 string attribute `name` of `loc`.
fn write_str_attr(loc: &Location, name: &str, value: &str) -> hdf5::Result<()> {
    let value = VarLenUnicode::from_str(value).map_err(|e| hdf5::Error::from(e.to_string()))?;
    loc.new_attr::<VarLenUnicode>()
        .create(name)?
        .write_scalar(&value)
}

/// Stores `value` as the scalar attribute `name` of `loc`.
fn write_scalar_attr<T: H5Type>(loc: &Location, name: &str, value: T) -> hdf5::Result<()> {
    loc.new_attr::<T>().create(name)?.write_scalar(&value)
}
