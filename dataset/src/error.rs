//! Why a dataset could not be read or written.

use std::path::PathBuf;

/// Why a dataset could not be read or written.
///
/// Every variant about a file names the file and the HDF5 object (`/data/demo_3/actions`, or an
/// attribute as `/data@problem_info`) it concerns.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or directory could not be listed or created.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What the operating system reported.
        source: std::io::Error,
    },
    /// The HDF5 library failed on an object of a file.
    #[error("{}: {object}: {source}", path.display())]
    Hdf5 {
        /// The file.
        path: PathBuf,
        /// The group, dataset or attribute the library failed on.
        object: String,
        /// What the library reported.
        source: hdf5::Error,
    },
    /// A file lacks a group, dataset or attribute the layout requires.
    #[error("{}: missing {field}", path.display())]
    Missing {
        /// The file.
        path: PathBuf,
        /// What is missing, such as `instruction` or `/data/demo_0/actions`.
        field: String,
    },
    /// A dataset or attribute of a file has a shape or type the layout does not allow.
    #[error("{}: {object} has {found}, expected {expected}", path.display())]
    Layout {
        /// The file.
        path: PathBuf,
        /// The dataset or attribute.
        object: String,
        /// What the layout requires.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// A string attribute of a file does not hold valid JSON.
    #[error("{}: {object} is not valid JSON: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The attribute.
        object: String,
        /// What the parser reported.
        source: serde_json::Error,
    },
    /// A field of a [`Demo`](crate::Demo) disagrees with the number of steps or the frame size.
    #[error("demonstration field {field}: expected {expected}, found {found}")]
    Shape {
        /// The field, with the step index where one row is at fault (`object_poses[2]`).
        field: String,
        /// What the field should hold.
        expected: String,
        /// What it holds.
        found: String,
    },
}

/// Wraps an HDF5 error on `object` of the file at `path`.
pub(crate) fn hdf5_error<'a>(
    path: &'a std::path::Path,
    object: &str,
) -> impl FnOnce(hdf5::Error) -> DatasetError + use<'a> {
    let object = object.to_string();
    move |source| DatasetError::Hdf5 {
        path: path.to_path_buf(),
        object,
        source,
    }
}
