//! `/health`, `/ready` and `/metrics` on every process: readiness follows what each process
//! needs, the metric names and types are the documented ones, counters move with the events,
//! and SIGTERM shuts a process down cleanly. Costs about 3 s.

use std::time::Duration;

use verispace_tests::harness::{http_get, metric, scrape, test_observation, Fabric, TestRobot};

fn metric_type<'a>(text: &'a str, name: &str) -> Option<&'a str> {
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("# TYPE {name} ")))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn endpoints_readiness_and_metric_names() {
    let mut fabric = Fabric::new().await;
    fabric.start_coordinator(&["k=8"]).await;
    let coord_http = fabric.coordinator().http;
    let end = std::time::Instant::now() + Duration::from_secs(20);
    while http_get(coord_http, "/health").await.map(|r| r.0) != Some(200) {
        assert!(
            std::time::Instant::now() < end,
            "coordinator /health never answered"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        http_get(coord_http, "/ready").await.unwrap().0,
        503,
        "not ready without sampler and replica"
    );
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric
        .wait_metric("verispace_live_samplers", &[], 1.0, Duration::from_secs(10))
        .await;
    assert_eq!(
        http_get(coord_http, "/ready").await.unwrap().0,
        503,
        "not ready without a replica"
    );
    fabric.start_test_replica("replica-0", 1.0, 0.2).await;
    fabric.wait_coordinator().await;
    assert_eq!(
        http_get(fabric.replicas[0].http, "/ready").await.unwrap().0,
        200
    );
    assert_eq!(
        http_get(fabric.samplers[0].http, "/health")
            .await
            .unwrap()
            .0,
        200
    );

    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let first = robot.first_step(0, Duration::from_secs(20)).await;
    for step in first..first + 5 {
        robot
            .step(
                &test_observation("arm-1", step, 64, 48),
                Duration::from_secs(5),
            )
            .await
            .unwrap();
    }

    let text = scrape(fabric.coordinator()).await;
    for (name, kind) in [
        ("verispace_step_duration_seconds", "histogram"),
        ("verispace_stage_duration_seconds", "histogram"),
        ("verispace_replica_score_duration_seconds", "histogram"),
        ("verispace_steps_total", "counter"),
        ("verispace_candidates_scored_total", "counter"),
        ("verispace_replica_timeouts_total", "counter"),
        ("verispace_replica_errors_total", "counter"),
        ("verispace_redispatches_total", "counter"),
        ("verispace_fallbacks_total", "counter"),
        ("verispace_superseded_drops_total", "counter"),
        ("verispace_rejected_inputs_total", "counter"),
        ("verispace_sampler_errors_total", "counter"),
        ("verispace_live_replicas", "gauge"),
        ("verispace_live_samplers", "gauge"),
    ] {
        assert_eq!(metric_type(&text, name), Some(kind), "{name} in:\n{text}");
    }
    let steps = (first + 5) as f64;
    assert_eq!(
        metric(&text, "verispace_step_duration_seconds_count", &[]),
        Some(steps)
    );
    for stage in ["sample", "verify", "select", "publish"] {
        assert_eq!(
            metric(
                &text,
                "verispace_stage_duration_seconds_count",
                &[("stage", stage)]
            ),
            Some(steps),
            "{stage}"
        );
    }
    assert_eq!(
        metric(&text, "verispace_candidates_scored_total", &[]),
        Some(steps * 8.0)
    );
    assert_eq!(
        metric(
            &text,
            "verispace_replica_score_duration_seconds_count",
            &[("replica", "replica-0")]
        ),
        Some(steps)
    );
    assert_eq!(
        metric(&text, "verispace_fallbacks_total", &[("policy", "hold")]),
        Some(0.0)
    );
    assert_eq!(
        metric(&text, "verispace_redispatches_total", &[]),
        Some(0.0)
    );

    let replica = scrape(&fabric.replicas[0]).await;
    assert_eq!(
        metric(&replica, "verispace_verifier_candidates_scored_total", &[]),
        Some(steps * 8.0)
    );
    assert_eq!(
        metric_type(&replica, "verispace_verifier_score_duration_seconds"),
        Some("histogram")
    );
    assert_eq!(
        metric_type(&replica, "verispace_verifier_scene_duration_seconds"),
        Some("histogram")
    );
    let sampler = scrape(&fabric.samplers[0]).await;
    assert_eq!(
        metric(
            &sampler,
            "verispace_sampler_requests_total",
            &[("outcome", "ok")]
        ),
        Some(steps)
    );

    for p in [&mut fabric.replicas[0], &mut fabric.samplers[0]] {
        let name = p.name.clone();
        assert_eq!(
            p.terminate(Duration::from_secs(10)),
            Some(0),
            "{name} exits cleanly on SIGTERM"
        );
    }
    let coordinator = fabric.coordinator.as_mut().unwrap();
    assert_eq!(
        coordinator.terminate(Duration::from_secs(10)),
        Some(0),
        "coordinator exits cleanly on SIGTERM"
    );
}
