//! Demonstration datasets in the robomimic/LIBERO HDF5 layout.
//!
//! The simulator writes its demonstrations with [`Writer`] (`verispace collect`), and training
//! and evaluation read them with [`Reader`], which also loads real LIBERO and robomimic files.
//! [`dataset_files`] lists the files of a dataset directory.
//!
//! # Layout
//!
//! One file holds any number of demonstrations of `N` steps each:
//!
//! ```text
//! /data                           group
//!   @total          u64           total number of steps over all demonstrations
//!   @env_args       string        JSON, whatever the writer passed to `Writer::create`
//!   @problem_info   string        JSON {"language_instruction": ...}, only when every
//!                                 demonstration of the file has the same instruction
//! /data/demo_0 ... /data/demo_{n-1}
//!   @num_samples    u64           N
//!   @instruction    string        the language instruction
//!   @meta           string        JSON, whatever the writer attached (task, seed, success, ...)
//!   actions                       f32 (N, 7)  [dx, dy, dz, droll, dpitch, dyaw, gripper]
//!   dones                         u8  (N,)    1 at the last step, else 0
//!   rewards                       f32 (N,)    1.0 at the last step if meta.success is true, else 0
//!   obs/agentview_rgb             u8  (N, H, W, 3)  one frame per chunk, deflate level 4
//!   obs/agentview_depth           f32 (N, H, W)     metres; one frame per chunk, shuffle + deflate
//!   obs/ee_pos                    f32 (N, 3)        end-effector position, base frame, metres
//!   obs/ee_quat                   f32 (N, 4)        end-effector orientation [x, y, z, w]
//!   obs/gripper                   f32 (N,)          opening, 1 open, 0 closed
//!   obs/camera_intrinsics         f32 (N, 4)        [fx, fy, cx, cy] in pixels
//!   obs/camera_extrinsics         f32 (N, 4, 4)     camera-to-base, row-major
//!   privileged/object_poses       f32 (N, M, 7)     [x, y, z, qx, qy, qz, qw] per object
//!     @names        string        JSON list of the M object names
//!   privileged/held               i32 (N,)          index of the held object, or -1
//! ```
//!
//! Everything under `obs/` and `privileged/` except `obs/agentview_rgb` is optional. Strings
//! are variable-length UTF-8, as h5py writes a `str` attribute.
//!
//! # Files written by others
//!
//! The reader takes demonstration groups named `demo_<k>` in numeric order (`demo_10` after
//! `demo_9`) and ignores any other member of `/data`. It accepts the robomimic image name
//! `obs/agentview_image` for `obs/agentview_rgb`, numeric datasets of any type HDF5 converts to
//! the one above (LIBERO stores `f64` actions and states), and takes the instruction from the
//! demonstration's `instruction` attribute or else from `language_instruction` in the
//! `problem_info` attribute of `/data`, where LIBERO keeps it. A demonstration with neither is
//! refused: robomimic files carry no instruction. Datasets of other names (LIBERO's
//! `obs/gripper_states` and `obs/joint_states`, robomimic's `obs/robot0_eef_pos`) are not read,
//! and absent optional fields read as `None`. Values are taken as stored: LIBERO's actions keep
//! their own gripper convention and its frames stay upside down.

mod demo;
mod error;
mod read;
mod write;

use std::path::{Path, PathBuf};

pub use demo::{Demo, ACTION_DIM};
pub use error::DatasetError;
pub use read::Reader;
pub use write::Writer;

/// Names of the groups, datasets and attributes of the layout, shared by reader and writer.
mod layout {
    pub const DATA: &str = "data";
    pub const TOTAL: &str = "total";
    pub const ENV_ARGS: &str = "env_args";
    pub const PROBLEM_INFO: &str = "problem_info";
    pub const LANGUAGE_INSTRUCTION: &str = "language_instruction";
    pub const DEMO_PREFIX: &str = "demo_";
    pub const NUM_SAMPLES: &str = "num_samples";
    pub const INSTRUCTION: &str = "instruction";
    pub const META: &str = "meta";
    pub const ACTIONS: &str = "actions";
    pub const DONES: &str = "dones";
    pub const REWARDS: &str = "rewards";
    pub const OBS: &str = "obs";
    pub const RGB: &str = "agentview_rgb";
    pub const RGB_ROBOMIMIC: &str = "agentview_image";
    pub const DEPTH: &str = "agentview_depth";
    pub const EE_POS: &str = "ee_pos";
    pub const EE_QUAT: &str = "ee_quat";
    pub const GRIPPER: &str = "gripper";
    pub const INTRINSICS: &str = "camera_intrinsics";
    pub const EXTRINSICS: &str = "camera_extrinsics";
    pub const PRIVILEGED: &str = "privileged";
    pub const OBJECT_POSES: &str = "object_poses";
    pub const NAMES: &str = "names";
    pub const HELD: &str = "held";
    /// The deflate level of the image datasets.
    pub const DEFLATE_LEVEL: u8 = 4;
}

/// Every `*.hdf5` file directly in the directory `path`, sorted by name, or `path` itself if it
/// is a file.
///
/// # Errors
///
/// [`DatasetError::Io`] if `path` does not exist or the directory cannot be listed.
pub fn dataset_files(path: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let io = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    if !path.metadata().map_err(io)?.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(path).map_err(io)? {
        let file = entry.map_err(io)?.path();
        if file.is_file() && file.extension().is_some_and(|ext| ext == "hdf5") {
            files.push(file);
        }
    }
    files.sort();
    Ok(files)
}
