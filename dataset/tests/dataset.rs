//! Round trips through our own files, and reading files that h5py wrote in the LIBERO and
//! robomimic layouts.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};

use serde_json::json;
use verispace_dataset::{dataset_files, DatasetError, Demo, Reader, Writer, ACTION_DIM};

/// Held while a test has HDF5 files open, and held alone while a test runs `python3`.
///
/// HDF5 opens files without close-on-exec and locks them, so a child process started while
/// another test has a file open inherits the lock, and that test's next open of the file fails
/// until the child exits.
static OPEN_FILES: RwLock<()> = RwLock::new(());

/// Lets this test open files alongside the other tests that do not start processes.
fn open_files() -> RwLockReadGuard<'static, ()> {
    OPEN_FILES.read().unwrap_or_else(PoisonError::into_inner)
}

/// Lets this test start processes while no other test has a file open.
fn start_processes() -> RwLockWriteGuard<'static, ()> {
    OPEN_FILES.write().unwrap_or_else(PoisonError::into_inner)
}

/// A demonstration of 3 steps of 4x5 frames with every optional field.
fn full_demo() -> Demo {
    let (n, h, w) = (3, 4, 5);
    Demo {
        instruction: "put the red cube in the bowl".into(),
        width: w,
        height: h,
        rgb: (0..n * h * w * 3).map(|i| (i * 7 % 256) as u8).collect(),
        depth: Some((0..n * h * w).map(|i| 0.5 + i as f32 * 0.01).collect()),
        actions: (0..n)
            .map(|t| std::array::from_fn(|j| t as f32 * 0.1 - j as f32 * 0.02))
            .collect(),
        ee_pos: Some((0..n).map(|t| [0.4, -0.1 + t as f32 * 0.05, 0.3]).collect()),
        ee_quat: Some(
            (0..n)
                .map(|t| [0.0, 0.0, (t as f32 * 0.1).sin(), (t as f32 * 0.1).cos()])
                .collect(),
        ),
        gripper: Some(vec![1.0, 0.5, 0.0]),
        intrinsics: Some(vec![[100.0, 101.0, 2.5, 2.0]; n]),
        extrinsics: Some(
            (0..n)
                .map(|t| std::array::from_fn(|k| (t * 16 + k) as f32))
                .collect(),
        ),
        object_names: vec!["red_cube".into(), "bowl".into()],
        object_poses: Some(
            (0..n)
                .map(|t| {
                    (0..2)
                        .map(|m| std::array::from_fn(|k| (t * 14 + m * 7 + k) as f32 * 0.1))
                        .collect()
                })
                .collect(),
        ),
        held: Some(vec![None, Some(0), Some(0)]),
        meta: json!({"task": "cube_in_bowl", "seed": 42, "success": true}),
    }
}

/// A demonstration of 3 steps of 4x5 frames with only the required fields.
fn minimal_demo(instruction: &str) -> Demo {
    let (n, h, w) = (3, 4, 5);
    Demo {
        instruction: instruction.into(),
        width: w,
        height: h,
        rgb: (0..n * h * w * 3).map(|i| (255 - i % 256) as u8).collect(),
        depth: None,
        actions: (0..n).map(|t| [t as f32; ACTION_DIM]).collect(),
        ee_pos: None,
        ee_quat: None,
        gripper: None,
        intrinsics: None,
        extrinsics: None,
        object_names: Vec::new(),
        object_poses: None,
        held: None,
        meta: serde_json::Value::Null,
    }
}

/// Writes `demos` into `name` in `dir` with `env_args` and returns the file's path.
fn write_file(dir: &Path, name: &str, env_args: &serde_json::Value, demos: &[Demo]) -> PathBuf {
    let mut writer = Writer::create(&dir.join(name), env_args).unwrap();
    for (i, demo) in demos.iter().enumerate() {
        assert_eq!(writer.add(demo).unwrap(), format!("demo_{i}"));
    }
    writer.finish().unwrap()
}

/// The attribute names of `/data` in the file at `path`.
fn data_attr_names(path: &Path) -> Vec<String> {
    hdf5::File::open(path)
        .unwrap()
        .group("data")
        .unwrap()
        .attr_names()
        .unwrap()
}

/// Runs `script` with `python3`, passing `args`; h5py and numpy must be installed.
fn run_python(dir: &Path, script: &str, args: &[&Path]) {
    let file = dir.join("script.py");
    std::fs::write(&file, script).unwrap();
    let output = Command::new("python3")
        .arg(&file)
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!("this test needs python3 with h5py and numpy, but python3 did not start: {e}")
        });
    assert!(
        output.status.success(),
        "python3 {} failed (this test needs python3 with h5py and numpy):\n{}",
        file.display(),
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn round_trip_with_different_instructions() {
    let _files = open_files();
    let dir = tempfile::tempdir().unwrap();
    let env_args = json!({"env_name": "verispace_tabletop", "env_kwargs": {"camera": [4, 5]}});
    let demos = [full_demo(), minimal_demo("open the drawer")];
    // A missing parent directory is created.
    let path = write_file(&dir.path().join("nested"), "demos.hdf5", &env_args, &demos);
    assert_eq!(path, dir.path().join("nested/demos.hdf5"));

    let reader = Reader::open(&path).unwrap();
    assert_eq!(reader.demo_names(), ["demo_0", "demo_1"]);
    assert_eq!(reader.env_args(), env_args);
    for (name, demo) in reader.demo_names().iter().zip(&demos) {
        assert_eq!(&reader.read(name).unwrap(), demo);
    }
    let back = reader.read("demo_0").unwrap();
    assert_eq!(back.len(), 3);
    assert_eq!(back.frame_rgb(1), &demos[0].rgb[60..120]);
    assert_eq!(
        back.frame_depth(2),
        Some(&demos[0].depth.as_ref().unwrap()[40..60])
    );
    assert_eq!(reader.read("demo_1").unwrap().frame_depth(0), None);

    let attrs = data_attr_names(&path);
    assert!(attrs.contains(&"total".to_string()), "{attrs:?}");
    assert!(!attrs.contains(&"problem_info".to_string()), "{attrs:?}");
}

#[test]
fn problem_info_when_instructions_agree() {
    let _files = open_files();
    let dir = tempfile::tempdir().unwrap();
    let mut second = full_demo();
    second.meta = json!({"success": false});
    let path = write_file(
        dir.path(),
        "same.hdf5",
        &json!({}),
        &[full_demo(), second.clone()],
    );

    let data = hdf5::File::open(&path).unwrap().group("data").unwrap();
    let info: hdf5::types::VarLenUnicode =
        data.attr("problem_info").unwrap().read_scalar().unwrap();
    let info: serde_json::Value = serde_json::from_str(info.as_str()).unwrap();
    assert_eq!(
        info,
        json!({"language_instruction": "put the red cube in the bowl"})
    );
    assert_eq!(data.attr("total").unwrap().read_scalar::<u64>().unwrap(), 6);
    assert_eq!(Reader::open(&path).unwrap().read("demo_1").unwrap(), second);
}

#[test]
fn demos_come_back_in_numeric_order() {
    let _files = open_files();
    let dir = tempfile::tempdir().unwrap();
    let demos: Vec<Demo> = (0..12)
        .map(|i| minimal_demo(&format!("task {i}")))
        .collect();
    let path = write_file(dir.path(), "many.hdf5", &json!(null), &demos);

    let reader = Reader::open(&path).unwrap();
    let expected: Vec<String> = (0..12).map(|i| format!("demo_{i}")).collect();
    assert_eq!(reader.demo_names(), expected);
    assert_eq!(reader.read("demo_10").unwrap().instruction, "task 10");
    assert_eq!(reader.env_args(), serde_json::Value::Null);
}

#[test]
fn privileged_state_without_objects_round_trips() {
    let _files = open_files();
    let dir = tempfile::tempdir().unwrap();
    let mut demo = minimal_demo("wave");
    demo.object_poses = Some(vec![Vec::new(); 3]);
    demo.held = Some(vec![None; 3]);
    let path = write_file(
        dir.path(),
        "empty_objects.hdf5",
        &json!({}),
        &[demo.clone()],
    );
    assert_eq!(Reader::open(&path).unwrap().read("demo_0").unwrap(), demo);
}

#[test]
fn add_refuses_depth_of_the_wrong_length() {
    let _files = open_files();
    let dir = tempfile::tempdir().unwrap();
    let mut demo = full_demo();
    demo.depth.as_mut().unwrap().pop();
    assert!(
        matches!(demo.validate(), Err(DatasetError::Shape { ref field, .. }) if field == "depth")
    );

    let mut writer = Writer::create(&dir.path().join("bad.hdf5"), &json!({})).unwrap();
    let err = writer.add(&demo).unwrap_err();
    assert!(
        matches!(err, DatasetError::Shape { ref field, .. } if field == "depth"),
        "{err:?}"
    );
    assert!(err.to_string().contains("depth"), "{err}");
    // The refused demonstration left nothing behind, and the next one takes its name.
    assert_eq!(writer.add(&full_demo()).unwrap(), "demo_0");
    let path = writer.finish().unwrap();
    assert_eq!(Reader::open(&path).unwrap().demo_names(), ["demo_0"]);
}

#[test]
fn add_refuses_a_demo_without_steps() {
    let _files = open_files();
    let dir = tempfile::tempdir().unwrap();
    let mut demo = minimal_demo("nothing");
    demo.actions.clear();
    demo.rgb.clear();
    let mut writer = Writer::create(&dir.path().join("empty.hdf5"), &json!({})).unwrap();
    let err = writer.add(&demo).unwrap_err();
    assert!(
        matches!(err, DatasetError::Shape { ref field, .. } if field == "actions"),
        "{err:?}"
    );
}

#[test]
fn dataset_files_lists_hdf5_files_sorted() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["b.hdf5", "a.hdf5", "notes.txt"] {
        std::fs::write(dir.path().join(name), b"").unwrap();
    }
    std::fs::create_dir(dir.path().join("sub.hdf5")).unwrap();
    let files = dataset_files(dir.path()).unwrap();
    assert_eq!(
        files,
        [dir.path().join("a.hdf5"), dir.path().join("b.hdf5")]
    );
    let single = dir.path().join("notes.txt");
    assert_eq!(dataset_files(&single).unwrap(), [single]);
    assert!(matches!(
        dataset_files(&dir.path().join("absent")),
        Err(DatasetError::Io { .. })
    ));
}

#[test]
fn h5py_reads_our_files() {
    let _files = start_processes();
    let dir = tempfile::tempdir().unwrap();
    let path = write_file(
        dir.path(),
        "ours.hdf5",
        &json!({"env_name": "tabletop"}),
        &[full_demo()],
    );
    let script = r#"
import json, sys
import h5py, numpy as np

with h5py.File(sys.argv[1], "r") as f:
    data = f["data"]
    for name in ("env_args", "problem_info"):
        assert isinstance(data.attrs[name], str), (name, type(data.attrs[name]))
    assert json.loads(data.attrs["env_args"]) == {"env_name": "tabletop"}
    assert json.loads(data.attrs["problem_info"]) == {"language_instruction": "put the red cube in the bowl"}
    assert data.attrs["total"] == 3
    demo = data["demo_0"]
    assert demo.attrs["num_samples"] == 3
    assert demo.attrs["instruction"] == "put the red cube in the bowl"
    assert json.loads(demo.attrs["meta"])["success"] is True
    assert demo["actions"].dtype == np.float32 and demo["actions"].shape == (3, 7)
    assert demo["dones"].dtype == np.uint8 and list(demo["dones"][:]) == [0, 0, 1]
    assert list(demo["rewards"][:]) == [0.0, 0.0, 1.0]
    rgb = demo["obs/agentview_rgb"]
    assert rgb.dtype == np.uint8 and rgb.shape == (3, 4, 5, 3), (rgb.dtype, rgb.shape)
    assert rgb.chunks == (1, 4, 5, 3) and rgb.compression == "gzip" and rgb.compression_opts == 4
    assert int(rgb[1, 0, 0, 0]) == (60 * 7) % 256
    depth = demo["obs/agentview_depth"]
    assert depth.shape == (3, 4, 5) and depth.chunks == (1, 4, 5) and depth.shuffle
    assert depth.compression == "gzip"
    assert demo["obs/camera_extrinsics"].shape == (3, 4, 4)
    assert demo["obs/camera_extrinsics"][1, 2, 3] == 16 + 2 * 4 + 3
    poses = demo["privileged/object_poses"]
    assert poses.shape == (3, 2, 7)
    assert json.loads(poses.attrs["names"]) == ["red_cube", "bowl"]
    assert demo["privileged/held"].dtype == np.int32 and list(demo["privileged/held"][:]) == [-1, 0, 0]
"#;
    run_python(dir.path(), script, &[&path]);
}

#[test]
fn reads_a_libero_file_written_by_h5py() {
    let _files = start_processes();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("libero.hdf5");
    let script = r#"
import json, sys
import h5py, numpy as np

with h5py.File(sys.argv[1], "w") as f:
    data = f.create_group("data")
    data.attrs["problem_info"] = json.dumps({
        "problem_name": "libero_tabletop_manipulation",
        "domain_name": "robosuite",
        "language_instruction": "put the black bowl on the plate",
    })
    data.attrs["env_args"] = json.dumps({"env_name": "Libero_Tabletop_Manipulation", "type": 1})
    data.attrs["bddl_file_name"] = "put_the_black_bowl_on_the_plate.bddl"
    data.attrs["total"] = 7
    for d, n in enumerate([3, 4]):
        demo = data.create_group(f"demo_{d}")
        demo.attrs["num_samples"] = n
        demo.attrs["model_file"] = "<mujoco model='libero'/>"
        t, y, x, c = np.meshgrid(np.arange(n), np.arange(8), np.arange(8), np.arange(3), indexing="ij")
        rgb = ((t * 97 + y * 31 + x * 7 + c * 3 + d * 50) % 256).astype(np.uint8)
        demo.create_dataset("obs/agentview_rgb", data=rgb)
        demo.create_dataset("obs/eye_in_hand_rgb", data=rgb[:, ::-1])
        demo.create_dataset("actions", data=np.array(
            [[t * 0.1 + j * 0.01 + 1.0 / 3.0 + d for j in range(7)] for t in range(n)], dtype=np.float64))
        demo.create_dataset("obs/ee_pos", data=np.array(
            [[t + 0.5 * k + 0.1 * d for k in range(3)] for t in range(n)], dtype=np.float64))
        demo.create_dataset("obs/gripper_states", data=np.full((n, 2), 0.04))
        demo.create_dataset("obs/joint_states", data=np.zeros((n, 7)))
        dones = np.zeros(n, dtype=np.uint8)
        dones[-1] = 1
        demo.create_dataset("dones", data=dones)
        demo.create_dataset("rewards", data=dones.astype(np.float64))
"#;
    run_python(dir.path(), script, &[&path]);

    let reader = Reader::open(&path).unwrap();
    assert_eq!(reader.demo_names(), ["demo_0", "demo_1"]);
    assert_eq!(
        reader.env_args()["env_name"],
        "Libero_Tabletop_Manipulation"
    );
    for (d, n) in [(0usize, 3usize), (1, 4)] {
        let demo = reader.read(&format!("demo_{d}")).unwrap();
        demo.validate().unwrap();
        assert_eq!(demo.instruction, "put the black bowl on the plate");
        assert_eq!((demo.len(), demo.height, demo.width), (n, 8, 8));
        assert_eq!(demo.rgb.len(), n * 8 * 8 * 3);
        for t in 0..n {
            let frame = demo.frame_rgb(t);
            for (i, &value) in frame.iter().enumerate() {
                let (y, x, c) = (i / 24, i / 3 % 8, i % 3);
                assert_eq!(
                    value as usize,
                    (t * 97 + y * 31 + x * 7 + c * 3 + d * 50) % 256
                );
            }
            for j in 0..ACTION_DIM {
                let stored = t as f64 * 0.1 + j as f64 * 0.01 + 1.0 / 3.0 + d as f64;
                assert_eq!(demo.actions[t][j], stored as f32);
            }
            let ee_pos = demo.ee_pos.as_ref().unwrap()[t];
            for (k, &value) in ee_pos.iter().enumerate() {
                assert_eq!(value, (t as f64 + 0.5 * k as f64 + 0.1 * d as f64) as f32);
            }
        }
        assert_eq!(demo.gripper, None);
        assert_eq!(
            (&demo.depth, &demo.ee_quat, &demo.object_poses),
            (&None, &None, &None)
        );
        assert!(demo.object_names.is_empty());
        assert_eq!(demo.meta, serde_json::Value::Null);
    }
}

#[test]
fn robomimic_file_without_instruction_is_refused() {
    let _files = start_processes();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("robomimic.hdf5");
    let script = r#"
import json, sys
import h5py, numpy as np

with h5py.File(sys.argv[1], "w") as f:
    data = f.create_group("data")
    data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1})
    data.attrs["total"] = 4
    for d in range(2):
        demo = data.create_group(f"demo_{d}")
        demo.attrs["num_samples"] = 2
        rgb = (np.arange(2 * 6 * 6 * 3) % 256).astype(np.uint8).reshape(2, 6, 6, 3)
        demo.create_dataset("obs/agentview_image", data=rgb)
        demo.create_dataset("obs/robot0_eef_pos", data=np.zeros((2, 3)))
        demo.create_dataset("actions", data=np.ones((2, 7)))
    data["demo_1"].attrs["instruction"] = "lift the cube"
    f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_1"]))
"#;
    run_python(dir.path(), script, &[&path]);

    let reader = Reader::open(&path).unwrap();
    let err = reader.read("demo_0").unwrap_err();
    assert!(
        matches!(err, DatasetError::Missing { ref field, .. } if field.contains("instruction"))
    );
    let message = err.to_string();
    assert!(
        message.contains("instruction") && message.contains("robomimic.hdf5"),
        "{message}"
    );

    // With an instruction attached, the robomimic image name is read.
    let demo = reader.read("demo_1").unwrap();
    assert_eq!(demo.instruction, "lift the cube");
    assert_eq!((demo.len(), demo.height, demo.width), (2, 6, 6));
    assert_eq!(
        demo.rgb,
        (0..2 * 6 * 6 * 3)
            .map(|i| (i % 256) as u8)
            .collect::<Vec<_>>()
    );
    assert_eq!(demo.actions, vec![[1.0; ACTION_DIM]; 2]);
    assert_eq!(demo.ee_pos, None);

    let err = reader.read("demo_7").unwrap_err();
    assert!(matches!(err, DatasetError::Missing { ref field, .. } if field == "/data/demo_7"));
}
