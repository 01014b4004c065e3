//! The robot-facing test vectors in `docs/protocol/`: this build encodes the canonical
//! messages to exactly those bytes and decodes those bytes back to the same messages.
//! `docs/protocol/check_vectors.py` checks the same files from Python. Regenerate them (after
//! a deliberate format change, with a version bump) with `VERISPACE_WRITE_VECTORS=1`.

use std::path::PathBuf;

use verispace_common::protocol::{
    self, ActionMsg, DecisionRecord, Rejection, StageTimings, StepFlags, PROTOCOL_VERSION,
};
use verispace_common::{Camera, Depth, Intrinsics, Limits, Observation, RobotState};

fn vectors_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/protocol")
}

/// A 2x2 observation with metric f32 depth.
fn observation_f32() -> Observation {
    Observation {
        v: PROTOCOL_VERSION,
        robot: "arm-1".into(),
        step: 7,
        stamp_ns: 1_700_000_000_123_456_789,
        instruction: "put carrot on plate".into(),
        camera: Camera {
            width: 2,
            height: 2,
            rgb: vec![255, 0, 0, 0, 255, 0, 0, 0, 255, 128, 128, 128],
            depth: Depth::from_metres(&[0.5, 0.75, 0.0, 1.25]),
            intrinsics: Intrinsics {
                fx: 2.0,
                fy: 2.0,
                cx: 1.0,
                cy: 1.0,
            },
            extrinsics: [
                1.0, 0.0, 0.0, 0.25, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0,
            ],
        },
        wrist_camera: None,
        state: RobotState {
            ee_position: [0.25, -0.125, 0.5],
            ee_orientation: [0.0, 0.0, 0.0, 1.0],
            gripper: 1.0,
        },
    }
}

/// The same scene with RealSense-style u16 depth (millimetres) and a wrist camera.
fn observation_u16() -> Observation {
    let mut obs = observation_f32();
    obs.step = 8;
    obs.camera.depth = Depth::from_u16(&[500, 750, 0, 1250], 0.001);
    let mut wrist = obs.camera.clone();
    wrist.width = 1;
    wrist.height = 1;
    wrist.rgb = vec![10, 20, 30];
    wrist.depth = Depth::from_u16(&[120], 0.001);
    obs.wrist_camera = Some(wrist);
    obs
}

fn action() -> ActionMsg {
    ActionMsg {
        v: PROTOCOL_VERSION,
        robot: "arm-1".into(),
        step: 7,
        action: [0.01, -0.02, 0.005, 0.0, 0.0, 0.125, 1.0],
        verified: true,
        flags: StepFlags::default(),
    }
}

fn decision() -> DecisionRecord {
    DecisionRecord {
        v: PROTOCOL_VERSION,
        robot: "arm-1".into(),
        step: 7,
        candidates: vec![
            [0.01, -0.02, 0.005, 0.0, 0.0, 0.125, 1.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ],
        scores: vec![Some(1.5), None],
        scored_by: vec![Some("verifier-0".into()), None],
        reasoning: vec![None, None],
        chosen: Some(0),
        action: Some([0.01, -0.02, 0.005, 0.0, 0.0, 0.125, 1.0]),
        timings: StageTimings {
            sample_ms: 20.5,
            verify_ms: 10.25,
            select_ms: 0.0,
            publish_ms: 0.125,
            total_ms: 31.0,
        },
        flags: StepFlags {
            degraded: true,
            ..Default::default()
        },
        note: Some("1 of 2 candidates scored before the deadline".into()),
    }
}

fn rejection() -> Rejection {
    let err = verispace_common::InputError::Empty {
        field: "instruction".into(),
    };
    Rejection::new("arm-1", Some(9), &err)
}

fn check<T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug>(
    name: &str,
    msg: &T,
) {
    let bytes = protocol::encode(msg);
    let path = vectors_dir().join(format!("{name}.hex"));
    if std::env::var_os("VERISPACE_WRITE_VECTORS").is_some() {
        std::fs::write(&path, hex::encode(&bytes) + "\n").unwrap();
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let expected = hex::decode(text.trim()).expect("hex");
    assert_eq!(
        hex::encode(&bytes),
        hex::encode(&expected),
        "{name}: encoding changed"
    );
    let back: T = protocol::decode(&expected, &Limits::default()).unwrap();
    assert_eq!(&back, msg, "{name}: decoding changed");
}

#[test]
fn vectors_match_this_build() {
    check("observation_f32", &observation_f32());
    check("observation_u16", &observation_u16());
    check("action", &action());
    check("decision", &decision());
    check("rejection", &rejection());
}

#[test]
fn canonical_observations_are_valid() {
    for obs in [observation_f32(), observation_u16()] {
        let bytes = protocol::encode(&obs);
        let back = protocol::decode_observation(&bytes, "arm-1", &Limits::default()).unwrap();
        let metres = back.camera.depth.metres();
        for (got, want) in metres.iter().zip([0.5, 0.75, 0.0, 1.25]) {
            assert!((got - want).abs() < 1e-6, "{metres:?}");
        }
    }
}

#[test]
fn a_future_version_is_named_as_such() {
    let mut obs = observation_f32();
    obs.v = 2;
    let err = protocol::decode_observation(&protocol::encode(&obs), "arm-1", &Limits::default())
        .unwrap_err();
    assert_eq!(err.reason(), "version");
    #[derive(serde::Serialize)]
    struct Other {
        v: u32,
        something: String,
    }
    let err = protocol::decode::<Observation>(
        &protocol::encode(&Other {
            v: 3,
            something: "x".into(),
        }),
        &Limits::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("version 3"), "{err}");
}
