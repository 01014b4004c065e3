//! Reading demonstrations from our files and from LIBERO and robomimic ones.

use std::path::{Path, PathBuf};

use hdf5::types::{TypeDescriptor, VarLenAscii, VarLenUnicode};
use hdf5::{Dataset, File, Group, H5Type, Location};

use crate::error::hdf5_error;
use crate::layout::*;
use crate::{DatasetError, Demo, ACTION_DIM};

/// An open dataset file, from which demonstrations are read one at a time.
pub struct Reader {
    path: PathBuf,
    data: Group,
    names: Vec<String>,
    env_args: serde_json::Value,
    shared_instruction: Option<String>,
}

impl Reader {
    /// Opens the file at `path` and lists its demonstrations.
    ///
    /// # Errors
    ///
    /// [`DatasetError::Hdf5`] if the file cannot be opened, [`DatasetError::Missing`] if it has
    /// no `/data` group, [`DatasetError::Json`] if its `env_args` or `problem_info` attribute is
    /// not JSON, and [`DatasetError::Layout`] if one of them is not a string.
    pub fn open(path: &Path) -> Result<Reader, DatasetError> {
        let file = File::open(path).map_err(hdf5_error(path, "/"))?;
        let data_path = format!("/{DATA}");
        if !file.link_exists(DATA) {
            return Err(DatasetError::Missing {
                path: path.to_path_buf(),
                field: data_path,
            });
        }
        let data = file.group(DATA).map_err(hdf5_error(path, &data_path))?;
        let mut demos: Vec<(u64, String)> = data
            .member_names()
            .map_err(hdf5_error(path, &data_path))?
            .into_iter()
            .filter_map(|name| Some((name.strip_prefix(DEMO_PREFIX)?.parse().ok()?, name)))
            .collect();
        demos.sort();
        let env_args = json_attr(path, &data, &data_path, ENV_ARGS)?.unwrap_or_default();
        let shared_instruction = json_attr(path, &data, &data_path, PROBLEM_INFO)?
            .and_then(|info| Some(info.get(LANGUAGE_INSTRUCTION)?.as_str()?.to_owned()));
        Ok(Reader {
            path: path.to_path_buf(),
            data,
            names: demos.into_iter().map(|(_, name)| name).collect(),
            env_args,
            shared_instruction,
        })
    }

    /// The names of the demonstrations, `demo_<k>` in increasing `k`.
    pub fn demo_names(&self) -> &[String] {
        &self.names
    }

    /// Reads the demonstration `name`, one of [`Reader::demo_names`].
    ///
    /// # Errors
    ///
    /// [`DatasetError::Missing`] if the demonstration, its actions, its images or its
    /// instruction are missing, [`DatasetError::Layout`] if a dataset has the wrong shape or
    /// type, [`DatasetError::Json`] if `meta` or the object names are not JSON, and
    /// [`DatasetError::Hdf5`] if reading fails.
    pub fn read(&self, name: &str) -> Result<Demo, DatasetError> {
        let group_path = format!("/{DATA}/{name}");
        if !self.data.link_exists(name) {
            return Err(self.missing(group_path));
        }
        let group = self
            .data
            .group(name)
            .map_err(hdf5_error(&self.path, &group_path))?;
        let demo = DemoGroup {
            path: &self.path,
            group_path: &group_path,
            group,
        };

        let instruction = match str_attr(&self.path, &demo.group, &group_path, INSTRUCTION)? {
            Some(instruction) => instruction,
            None => self.shared_instruction.clone().ok_or_else(|| {
                self.missing(format!(
                    "instruction (neither {group_path}@{INSTRUCTION} nor \
                     {LANGUAGE_INSTRUCTION} in /{DATA}@{PROBLEM_INFO})"
                ))
            })?,
        };
        let meta = json_attr(&self.path, &demo.group, &group_path, META)?.unwrap_or_default();

        let actions_ds = demo.required(ACTIONS)?;
        let n = demo.shape(ACTIONS, &actions_ds, &[None, Some(ACTION_DIM)])?[0];
        let actions = rows(demo.read::<f32>(ACTIONS, &actions_ds)?);

        let rgb_name = [RGB, RGB_ROBOMIMIC]
            .into_iter()
            .map(|name| format!("{OBS}/{name}"))
            .find(|name| demo.group.link_exists(name))
            .ok_or_else(|| self.missing(format!("{group_path}/{OBS}/{RGB}")))?;
        let rgb_ds = demo
            .group
            .dataset(&rgb_name)
            .map_err(demo.error(&rgb_name))?;
        let shape = demo.shape(&rgb_name, &rgb_ds, &[Some(n), None, None, Some(3)])?;
        let (height, width) = (shape[1], shape[2]);
        let rgb_type = rgb_ds.dtype().map_err(demo.error(&rgb_name))?;
        if !rgb_type.is::<u8>() {
            let found = rgb_type.to_descriptor().map_err(demo.error(&rgb_name))?;
            return Err(demo.layout(&rgb_name, "type uint8", format!("type {found}")));
        }
        let rgb = demo.read::<u8>(&rgb_name, &rgb_ds)?;

        let depth = demo.optional::<f32>(&format!("{OBS}/{DEPTH}"), &[n, height, width])?;
        let ee_pos = demo
            .optional::<f32>(&format!("{OBS}/{EE_POS}"), &[n, 3])?
            .map(rows);
        let ee_quat = demo
            .optional::<f32>(&format!("{OBS}/{EE_QUAT}"), &[n, 4])?
            .map(rows);
        let gripper = demo.optional::<f32>(&format!("{OBS}/{GRIPPER}"), &[n])?;
        let intrinsics = demo
            .optional::<f32>(&format!("{OBS}/{INTRINSICS}"), &[n, 4])?
            .map(rows);
        let extrinsics = demo
            .optional::<f32>(&format!("{OBS}/{EXTRINSICS}"), &[n, 4, 4])?
            .map(rows);

        let (object_names, object_poses) = match demo.object_poses(n)? {
            Some((names, poses)) => (names, Some(poses)),
            None => (Vec::new(), None),
        };
        let held_name = format!("{PRIVILEGED}/{HELD}");
        let held = demo
            .optional::<i32>(&held_name, &[n])?
            .map(|held| {
                let objects = object_poses.as_ref().map(|_| object_names.len());
                held.into_iter()
                    .enumerate()
                    .map(|(t, i)| held_index(t, i, objects))
                    .collect::<Result<Vec<_>, _>>()
            })
            .transpose()
            .map_err(|(expected, found)| demo.layout(&held_name, &expected, found))?;

        Ok(Demo {
            instruction,
            width,
            height,
            rgb,
            depth,
            actions,
            ee_pos,
            ee_quat,
            gripper,
            intrinsics,
            extrinsics,
            object_names,
            object_poses,
            held,
            meta,
        })
    }

    /// The `env_args` attribute of `/data`, parsed; `Null` when the file has none.
    pub fn env_args(&self) -> serde_json::Value {
        self.env_args.clone()
    }

    /// The error for `field` missing from this file.
    fn missing(&self, field: String) -> DatasetError {
        DatasetError::Missing {
            path: self.path.clone(),
            field,
        }
    }
}

/// One demonstration group of a file, with what its errors name.
struct DemoGroup<'a> {
    path: &'a Path,
    group_path: &'a str,
    group: Group,
}

impl<'a> DemoGroup<'a> {
    /// Wraps an HDF5 error on the member `name`.
    fn error(&self, name: &str) -> impl FnOnce(hdf5::Error) -> DatasetError + use<'a> {
        hdf5_error(self.path, &format!("{}/{name}", self.group_path))
    }

    /// The error for the member `name` holding `found` where the layout wants `expected`.
    fn layout(&self, name: &str, expected: &str, found: String) -> DatasetError {
        DatasetError::Layout {
            path: self.path.to_path_buf(),
            object: format!("{}/{name}", self.group_path),
            expected: expected.into(),
            found,
        }
    }

    /// Opens the dataset `name`, which the layout requires.
    fn required(&self, name: &str) -> Result<Dataset, DatasetError> {
        if !self.group.link_exists(name) {
            return Err(DatasetError::Missing {
                path: self.path.to_path_buf(),
                field: format!("{}/{name}", self.group_path),
            });
        }
        self.group.dataset(name).map_err(self.error(name))
    }

    /// Checks the shape of the dataset `name` against `expected`, where `None` allows any
    /// extent, and returns it.
    fn shape(
        &self,
        name: &str,
        dataset: &Dataset,
        expected: &[Option<usize>],
    ) -> Result<Vec<usize>, DatasetError> {
        let shape = dataset.shape();
        let fits = shape.len() == expected.len()
            && shape
                .iter()
                .zip(expected)
                .all(|(s, e)| e.is_none_or(|e| e == *s));
        if fits {
            return Ok(shape);
        }
        let expected: Vec<String> = expected
            .iter()
            .map(|e| e.map_or("any".into(), |e| e.to_string()))
            .collect();
        let found: Vec<String> = shape.iter().map(ToString::to_string).collect();
        Err(self.layout(
            name,
            &format!("shape ({})", expected.join(", ")),
            format!("shape ({})", found.join(", ")),
        ))
    }

    /// Reads all of the dataset `name`, converted to `T`, in row-major order.
    fn read<T: H5Type>(&self, name: &str, dataset: &Dataset) -> Result<Vec<T>, DatasetError> {
        dataset.read_raw::<T>().map_err(self.error(name))
    }

    /// Reads the dataset `name` of exactly `shape`, if the group has it.
    fn optional<T: H5Type>(
        &self,
        name: &str,
        shape: &[usize],
    ) -> Result<Option<Vec<T>>, DatasetError> {
        if !self.group.link_exists(name) {
            return Ok(None);
        }
        let dataset = self.group.dataset(name).map_err(self.error(name))?;
        let expected: Vec<Option<usize>> = shape.iter().copied().map(Some).collect();
        self.shape(name, &dataset, &expected)?;
        self.read(name, &dataset).map(Some)
    }

    /// Reads the object names of the `names` attribute of `privileged/object_poses` and the
    /// poses of `n` steps, if the group has them.
    fn object_poses(
        &self,
        n: usize,
    ) -> Result<Option<(Vec<String>, Vec<Vec<[f32; 7]>>)>, DatasetError> {
        let name = format!("{PRIVILEGED}/{OBJECT_POSES}");
        if !self.group.link_exists(&name) {
            return Ok(None);
        }
        let dataset = self.group.dataset(&name).map_err(self.error(&name))?;
        let m = self.shape(&name, &dataset, &[Some(n), None, Some(7)])?[1];
        let object = format!("{}/{name}", self.group_path);
        let names = json_attr(self.path, &dataset, &object, NAMES)?.ok_or_else(|| {
            DatasetError::Missing {
                path: self.path.to_path_buf(),
                field: format!("{object}@{NAMES}"),
            }
        })?;
        let names: Vec<String> =
            serde_json::from_value(names).map_err(|source| DatasetError::Json {
                path: self.path.to_path_buf(),
                object: format!("{object}@{NAMES}"),
                source,
            })?;
        if names.len() != m {
            return Err(self.layout(
                &format!("{name}@{NAMES}"),
                &format!("{m} names, one per object"),
                format!("{} names", names.len()),
            ));
        }
        let poses = if m == 0 {
            vec![Vec::new(); n]
        } else {
            let poses: Vec<[f32; 7]> = rows(self.read::<f32>(&name, &dataset)?);
            poses.chunks(m).map(<[_]>::to_vec).collect()
        };
        Ok(Some((names, poses)))
    }
}

/// The held object of step `t` from its stored index `i`: `-1` for none, else an index below
/// `objects` when the number of objects is known; `(expected, found)` otherwise.
fn held_index(t: usize, i: i32, objects: Option<usize>) -> Result<Option<usize>, (String, String)> {
    let index = usize::try_from(i).ok();
    match (index, objects) {
        _ if i == -1 => Ok(None),
        (Some(index), None) => Ok(Some(index)),
        (Some(index), Some(objects)) if index < objects => Ok(Some(index)),
        _ => Err((
            match objects {
                Some(objects) => format!("-1 or an object index below {objects}"),
                None => "-1 or an object index".into(),
            },
            format!("{i} at step {t}"),
        )),
    }
}

/// Splits row-major values into rows of `K`.
fn rows<const K: usize>(values: Vec<f32>) -> Vec<[f32; K]> {
    values
        .chunks_exact(K)
        .map(|row| {
            row.try_into()
                .expect("chunks_exact yields rows of K values")
        })
        .collect()
}

/// The string attribute `name` of `loc` (the object `object`), if it has one.
fn str_attr(
    path: &Path,
    loc: &Location,
    object: &str,
    name: &str,
) -> Result<Option<String>, DatasetError> {
    let attr_path = format!("{object}@{name}");
    let err = || hdf5_error(path, &attr_path);
    if !loc.attr_names().map_err(err())?.iter().any(|n| n == name) {
        return Ok(None);
    }
    let attr = loc.attr(name).map_err(err())?;
    let value = match attr
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(err())?
    {
        TypeDescriptor::VarLenUnicode => attr
            .read_scalar::<VarLenUnicode>()
            .map_err(err())?
            .as_str()
            .to_owned(),
        TypeDescriptor::VarLenAscii => attr
            .read_scalar::<VarLenAscii>()
            .map_err(err())?
            .as_str()
            .to_owned(),
        other => {
            return Err(DatasetError::Layout {
                path: path.to_path_buf(),
                object: attr_path,
                expected: "a variable-length string".into(),
                found: format!("type {other}"),
            })
        }
    };
    Ok(Some(value))
}

/// The string attribute `name` of `loc` (the object `object`) parsed as JSON, if it has one.
fn json_attr(
    path: &Path,
    loc: &Location,
    object: &str,
    name: &str,
) -> Result<Option<serde_json::Value>, DatasetError> {
    str_attr(path, loc, object, name)?
        .map(|text| {
            serde_json::from_str(&text).map_err(|source| DatasetError::Json {
                path: path.to_path_buf(),
                object: format!("{object}@{name}"),
                source,
            })
        })
        .transpose()
}
