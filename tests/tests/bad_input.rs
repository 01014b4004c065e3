//! Bad input at every boundary: each gets a typed error naming the field (a rejection message
//! to the robot, an error reply to a querier), is logged and counted, and the processes stay up
//! and serve the next good step. Costs about 5 s.

use std::time::Duration;

use verispace_common::internal::{
    self, ErrorReply, IndexedAction, PublishedShare, SampleRequest, ScoreRequest,
};
use verispace_common::{keys, Action, Depth, Observation};
use verispace_tests::harness::{self, metric, scrape, test_observation, Fabric, TestRobot};

/// Sends `payload` to a queryable and returns its error reply.
async fn error_reply(session: &zenoh::Session, key: String, payload: Vec<u8>) -> ErrorReply {
    let err = harness::query_once(session, key, payload)
        .await
        .expect_err("an error reply");
    internal::decode(&err).expect("a typed error reply")
}

/// The inputs a process refused for `reason`, from its metrics text.
fn rejected(text: &str, reason: &str) -> f64 {
    metric(
        text,
        "verispace_rejected_inputs_total",
        &[("reason", reason)],
    )
    .expect("every reason is exported")
}

fn with(step: u64, f: impl FnOnce(&mut Observation)) -> Observation {
    let mut obs = test_observation("arm-1", step, 64, 48);
    f(&mut obs);
    obs
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_clearly_and_good_steps_continue() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.2).await;
    fabric
        .start_coordinator(&["k=8", "limits.max_message_bytes=1000000"])
        .await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let step = robot.first_step(0, Duration::from_secs(20)).await;

    let nan_at = |data: &mut Vec<u8>, i: usize, v: f32| {
        data[i * 4..i * 4 + 4].copy_from_slice(&v.to_le_bytes())
    };
    let cases: Vec<(&str, Vec<u8>, &str, &str)> = vec![
        (
            "malformed bytes",
            vec![0xc1, 0x00, 0xff, 0x13],
            "malformed",
            "",
        ),
        (
            "depth smaller than the image",
            verispace_common::protocol::encode(&with(step, |o| {
                o.camera.depth = Depth::from_metres(&[0.5; 10])
            })),
            "size_mismatch",
            "camera.depth.data",
        ),
        (
            "rgb larger than width x height",
            verispace_common::protocol::encode(&with(step, |o| o.camera.rgb.push(0))),
            "size_mismatch",
            "camera.rgb",
        ),
        (
            "NaN in depth",
            verispace_common::protocol::encode(&with(step, |o| {
                nan_at(&mut o.camera.depth.data, 17, f32::NAN)
            })),
            "non_finite",
            "camera.depth.data",
        ),
        (
            "Inf in depth",
            verispace_common::protocol::encode(&with(step, |o| {
                nan_at(&mut o.camera.depth.data, 3, f32::INFINITY)
            })),
            "non_finite",
            "camera.depth.data",
        ),
        (
            "Inf in intrinsics",
            verispace_common::protocol::encode(&with(step, |o| {
                o.camera.intrinsics.fx = f32::INFINITY
            })),
            "non_finite",
            "camera.intrinsics",
        ),
        (
            "NaN in extrinsics",
            verispace_common::protocol::encode(&with(step, |o| o.camera.extrinsics[3] = f32::NAN)),
            "non_finite",
            "camera.extrinsics",
        ),
        (
            "oversized message",
            verispace_common::protocol::encode(&test_observation("arm-1", step, 640, 480)),
            "too_large",
            "message",
        ),
        (
            "empty instruction",
            verispace_common::protocol::encode(&with(step, |o| o.instruction = "  ".into())),
            "empty",
            "instruction",
        ),
        (
            "robot id differs from the key",
            verispace_common::protocol::encode(&with(step, |o| o.robot = "arm-2".into())),
            "key_mismatch",
            "robot",
        ),
    ];
    for (what, bytes, reason, field) in &cases {
        robot.publish_raw(bytes.clone()).await;
        let r = robot
            .next_rejection(Duration::from_secs(3))
            .await
            .unwrap_or_else(|| panic!("no rejection for {what}"));
        assert_eq!(
            (r.reason.as_str(), r.field.as_str()),
            (*reason, *field),
            "{what}: {}",
            r.message
        );
        assert!(!r.message.is_empty());
        if *reason == "too_large" {
            assert!(
                r.message.contains("1000000"),
                "the error names the limit: {}",
                r.message
            );
        } else if *reason != "malformed" {
            assert_eq!(r.step, Some(step), "{what}: the rejection names the step");
        }
    }
    assert!(
        robot
            .next_action(Duration::from_millis(300))
            .await
            .is_none(),
        "no action for refused observations"
    );

    // Queriers get typed error replies: k = 0 and k over the limit, malformed requests.
    let session = &fabric.router.session;
    for (k, what) in [(0u32, "k = 0"), (65, "k over the limit")] {
        let req = SampleRequest {
            robot: "arm-1".into(),
            step,
            k,
            temperature: 1.0,
            publish_tag: None,
        };
        let e = error_reply(session, keys::sampler("sampler-a"), internal::encode(&req)).await;
        assert_eq!(e.kind, "out_of_range", "{what}");
        assert!(
            e.message.contains("`k`") && e.message.contains("[1, 64]"),
            "{what}: {}",
            e.message
        );
    }
    let req = SampleRequest {
        robot: "arm-1".into(),
        step,
        k: 4,
        temperature: f32::NAN,
        publish_tag: None,
    };
    let e = error_reply(session, keys::sampler("sampler-a"), internal::encode(&req)).await;
    assert!(
        e.kind == "non_finite" && e.message.contains("temperature"),
        "{e:?}"
    );
    let e = error_reply(session, keys::sampler("sampler-a"), vec![1, 0, 0xff]).await;
    assert_eq!(e.kind, "malformed");
    let e = error_reply(session, keys::score("replica-0"), b"junk".to_vec()).await;
    assert_eq!(e.kind, "malformed");
    let none = ScoreRequest {
        robot: "arm-1".into(),
        step,
        candidates: vec![],
        published: None,
    };
    let e = error_reply(session, keys::score("replica-0"), internal::encode(&none)).await;
    assert_eq!(e.kind, "out_of_range");
    assert!(e.message.contains("candidates"));
    let nan = ScoreRequest {
        robot: "arm-1".into(),
        step,
        candidates: vec![IndexedAction {
            index: 0,
            action: Action([f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
        }],
        published: None,
    };
    let e = error_reply(session, keys::score("replica-0"), internal::encode(&nan)).await;
    assert_eq!(e.kind, "non_finite");
    let unknown = ScoreRequest {
        robot: "never-seen".into(),
        step: 5,
        candidates: vec![IndexedAction {
            index: 0,
            action: Action([0.0; 7]),
        }],
        published: None,
    };
    let e = error_reply(
        session,
        keys::score("replica-0"),
        internal::encode(&unknown),
    )
    .await;
    assert_eq!(e.kind, "unavailable", "an observation nobody has: {e:?}");

    // Shares of a published candidate set: an empty range, a request that also carries
    // candidates, and a set nobody publishes (refused once its wait is over).
    let share = |start, end| PublishedShare {
        tag: 99,
        start,
        end,
        wait_ms: 100,
    };
    let empty = ScoreRequest {
        robot: "arm-1".into(),
        step,
        candidates: vec![],
        published: Some(share(3, 3)),
    };
    let e = error_reply(session, keys::score("replica-0"), internal::encode(&empty)).await;
    assert!(
        e.kind == "out_of_range" && e.message.contains("published"),
        "{e:?}"
    );
    let both = ScoreRequest {
        published: Some(share(0, 1)),
        ..nan.clone()
    };
    let e = error_reply(session, keys::score("replica-0"), internal::encode(&both)).await;
    assert_eq!(e.kind, "malformed", "{e:?}");
    let unpublished = ScoreRequest {
        published: Some(share(0, 2)),
        ..empty
    };
    let e = error_reply(
        session,
        keys::score("replica-0"),
        internal::encode(&unpublished),
    )
    .await;
    assert!(
        e.kind == "unavailable" && e.message.contains("not published within 100 ms"),
        "{e:?}"
    );
    // A candidate set that is not one is refused by the replica, which stays up.
    session
        .put(keys::candidates("arm-1"), b"junk".to_vec())
        .await
        .unwrap();

    // Everything is still up and the next good step is verified.
    assert!(fabric.coordinator.as_mut().unwrap().is_running());
    assert!(fabric.samplers[0].is_running() && fabric.replicas[0].is_running());
    let (action, _) = robot
        .step(
            &test_observation("arm-1", step + 1, 64, 48),
            Duration::from_secs(5),
        )
        .await
        .unwrap();
    assert!(action.verified);

    let text = scrape(fabric.coordinator()).await;
    let count = |reason| rejected(&text, reason);
    assert_eq!(count("malformed"), 1.0);
    assert_eq!(count("size_mismatch"), 2.0);
    assert_eq!(count("non_finite"), 4.0);
    assert_eq!(count("too_large"), 1.0);
    assert_eq!(count("empty"), 1.0);
    assert_eq!(count("key_mismatch"), 1.0);
    // The junk observation (every subscriber refuses it), the junk score request, the one with
    // candidates and a share, and the junk candidate set.
    let replica_text = scrape(&fabric.replicas[0]).await;
    assert_eq!(rejected(&replica_text, "malformed"), 4.0);
    let sampler_text = scrape(&fabric.samplers[0]).await;
    assert!(rejected(&sampler_text, "out_of_range") >= 2.0);
}
