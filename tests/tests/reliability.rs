//! Failures on real processes: a replica SIGKILLed mid-run, every replica gone and a new one
//! joining, a hung replica, and observations superseded by newer ones. Costs about 20 s.

use std::time::{Duration, Instant};

use verispace_common::Action;
use verispace_tests::harness::{metric, scrape, test_observation, Fabric, TestRobot};

/// SIGKILL one of three replicas in the middle of a 240-step run, while it is scoring: every
/// step still gets a verified action, because the deadline leaves room for a re-dispatch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failover_keeps_every_step_verified() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    for r in 0..3 {
        fabric
            .start_test_replica(&format!("replica-{r}"), 1.0, 5.0)
            .await;
    }
    fabric
        .start_coordinator(&["k=8", "step_deadline_ms=1500"])
        .await;
    fabric.wait_coordinator().await;
    fabric
        .wait_metric("verispace_live_replicas", &[], 3.0, Duration::from_secs(10))
        .await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let first = robot.first_step(0, Duration::from_secs(20)).await;

    const STEPS: u64 = 240;
    const KILL_AT: u64 = 80;
    let mut verified = 0;
    let mut fallbacks = 0;
    let mut scored_by_killed_after = 0;
    for step in first..first + STEPS {
        let obs = test_observation("arm-1", step, 224, 224);
        let result = if step == first + KILL_AT {
            // Kill while the step is being scored (sampling 1 ms, scoring 15 ms per replica).
            robot.publish(&obs).await;
            tokio::time::sleep(Duration::from_millis(6)).await;
            fabric.replicas[1].kill();
            let action = robot
                .next_action(Duration::from_secs(5))
                .await
                .expect("action after the kill");
            let record = robot
                .next_decision(Duration::from_secs(5))
                .await
                .expect("record after the kill");
            (action, record)
        } else {
            robot.step(&obs, Duration::from_secs(5)).await.unwrap()
        };
        let (action, record) = result;
        assert_eq!(action.step, step);
        if action.verified && record.scores.iter().all(|s| s.is_some()) {
            verified += 1;
        }
        if record.flags.fallback {
            fallbacks += 1;
        }
        if step > first + KILL_AT + 1
            && record
                .scored_by
                .iter()
                .any(|r| r.as_deref() == Some("replica-1"))
        {
            scored_by_killed_after += 1;
        }
    }
    assert_eq!(
        verified, STEPS,
        "every step verified with all candidates scored"
    );
    assert_eq!(fallbacks, 0);
    assert_eq!(
        scored_by_killed_after, 0,
        "the killed replica is not used after it died"
    );
    let text = scrape(fabric.coordinator()).await;
    assert_eq!(metric(&text, "verispace_live_replicas", &[]), Some(2.0));
    let redispatches = metric(&text, "verispace_redispatches_total", &[]).unwrap();
    let errors = metric(
        &text,
        "verispace_replica_errors_total",
        &[("replica", "replica-1")],
    )
    .unwrap();
    let timeouts = metric(
        &text,
        "verispace_replica_timeouts_total",
        &[("replica", "replica-1")],
    )
    .unwrap();
    assert!(
        redispatches >= 1.0,
        "the killed replica's subset was re-dispatched: {redispatches}"
    );
    assert_eq!(
        redispatches,
        errors + timeouts,
        "every failed attempt was re-dispatched"
    );
    assert_eq!(
        metric(&text, "verispace_steps_total", &[("outcome", "verified")]),
        Some((STEPS + first) as f64)
    );
}

/// With every replica gone, the fallback arrives within the deadline, flagged; a replica
/// that joins afterwards is used from the next step, without restarting the coordinator.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fallback_then_recovery_when_a_replica_joins() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.5).await;
    fabric
        .start_coordinator(&["k=8", "step_deadline_ms=300", r#"fallback="hold""#])
        .await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let mut step = robot.first_step(0, Duration::from_secs(20)).await;

    fabric.replicas[0].kill();
    fabric
        .wait_metric("verispace_live_replicas", &[], 0.0, Duration::from_secs(15))
        .await;
    for _ in 0..3 {
        let obs = test_observation("arm-1", step, 224, 224);
        let t = Instant::now();
        let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
        let elapsed = t.elapsed();
        assert!(
            elapsed < Duration::from_millis(300 + 150),
            "fallback took {elapsed:?}"
        );
        assert!(record.flags.fallback && !action.verified, "{record:?}");
        assert_eq!(action.step, step, "never an action from an earlier step");
        assert_eq!(action.action, Action::hold(obs.state.gripper).0);
        assert_eq!(record.chosen, None);
        assert_eq!(
            record.candidates.len(),
            8,
            "the candidates are still reported"
        );
        step += 1;
    }
    let text = scrape(fabric.coordinator()).await;
    assert_eq!(
        metric(&text, "verispace_fallbacks_total", &[("policy", "hold")]),
        Some(3.0)
    );

    fabric.start_test_replica("replica-late", 1.0, 0.5).await;
    fabric
        .wait_metric("verispace_live_replicas", &[], 1.0, Duration::from_secs(10))
        .await;
    let obs = test_observation("arm-1", step, 224, 224);
    let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
    assert!(action.verified && !record.flags.fallback, "{record:?}");
    assert!(record
        .scored_by
        .iter()
        .all(|r| r.as_deref() == Some("replica-late")));
}

/// A hung replica (SIGSTOP keeps its link and its liveliness token alive) times out; with no
/// other replica the `first-candidate` fallback is sent before the deadline. After SIGCONT it
/// scores again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hung_replica_times_out_into_first_candidate_fallback() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.5).await;
    fabric
        .start_coordinator(&[
            "k=4",
            "step_deadline_ms=400",
            r#"fallback="first-candidate""#,
        ])
        .await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let step = robot.first_step(0, Duration::from_secs(20)).await;

    let pid = fabric.replicas[0].pid().expect("running");
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    let obs = test_observation("arm-1", step, 224, 224);
    let t = Instant::now();
    let result = robot.step(&obs, Duration::from_secs(5)).await;
    let elapsed = t.elapsed();
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    let (action, record) = result.unwrap();
    assert!(
        elapsed < Duration::from_millis(400 + 150),
        "fallback took {elapsed:?}"
    );
    assert!(record.flags.fallback && !action.verified);
    assert_eq!(record.chosen, Some(0));
    assert_eq!(action.action, record.candidates[0]);
    let text = scrape(fabric.coordinator()).await;
    assert_eq!(
        metric(
            &text,
            "verispace_replica_timeouts_total",
            &[("replica", "replica-0")]
        ),
        Some(1.0)
    );
    assert_eq!(
        metric(
            &text,
            "verispace_fallbacks_total",
            &[("policy", "first-candidate")]
        ),
        Some(1.0)
    );

    let obs = test_observation("arm-1", step + 1, 224, 224);
    let (action, _) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
    assert!(action.verified, "the replica scores again after SIGCONT");
}

/// An observation replaced by a newer one before its step starts is dropped, counted and
/// reported; the step in progress is flagged as superseded; nothing queues.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn superseded_observations_are_dropped_and_reported() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-slow", 150.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.5).await;
    fabric.start_coordinator(&["k=4"]).await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let s = robot.first_step(0, Duration::from_secs(20)).await;

    for step in s..s + 3 {
        robot
            .publish(&test_observation("arm-1", step, 64, 48))
            .await;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut records = vec![];
    while let Some(r) = robot.next_decision(Duration::from_secs(2)).await {
        records.push(r);
        if records.len() == 3 {
            break;
        }
    }
    let mut actions = vec![];
    while let Some(a) = robot.next_action(Duration::from_millis(500)).await {
        actions.push(a);
    }
    let steps: Vec<u64> = actions.iter().map(|a| a.step).collect();
    assert_eq!(
        steps,
        vec![s, s + 2],
        "the middle observation gets no action"
    );
    assert!(
        actions[0].flags.superseded,
        "the step in progress when newer ones arrived is flagged"
    );
    let dropped = records
        .iter()
        .find(|r| r.step == s + 1)
        .expect("a record for the dropped step");
    assert!(dropped.flags.superseded && dropped.action.is_none());
    let text = scrape(fabric.coordinator()).await;
    assert_eq!(
        metric(&text, "verispace_superseded_drops_total", &[]),
        Some(1.0)
    );
}

/// A replica that joins after an observation was published fetches it from the
/// coordinator's store when asked to score it, instead of failing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_replica_fetches_a_missed_observation() {
    use verispace_common::internal::{self, IndexedAction, ScoreReply, ScoreRequest};
    use verispace_common::keys;
    use verispace_tests::doubles::{reference_score, scripted_candidate};

    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.5).await;
    fabric.start_coordinator(&["k=4"]).await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let step = robot.first_step(0, Duration::from_secs(20)).await;
    let obs = test_observation("arm-1", step, 224, 224);
    robot.step(&obs, Duration::from_secs(5)).await.unwrap();

    // This replica was not running when the observation was published.
    fabric.start_test_replica("replica-late", 1.0, 0.5).await;
    let candidate = scripted_candidate(step, 2);
    let request = ScoreRequest {
        robot: "arm-1".into(),
        step,
        candidates: vec![IndexedAction {
            index: 2,
            action: candidate,
        }],
        published: None,
    };
    let reply = verispace_tests::harness::query_once(
        &fabric.router.session,
        keys::score("replica-late"),
        internal::encode(&request),
    )
    .await
    .expect("a score, not an error");
    let scored: ScoreReply = internal::decode(&reply).unwrap();
    assert!(scored.fetched_observation);
    assert_eq!(scored.scores, vec![reference_score(step, &candidate)]);
    let text = scrape(&fabric.replicas[1]).await;
    assert_eq!(
        metric(&text, "verispace_verifier_observations_fetched_total", &[]),
        Some(1.0)
    );
    let coord = scrape(fabric.coordinator()).await;
    assert_eq!(
        metric(&coord, "verispace_store_observations_served_total", &[]),
        Some(1.0)
    );
}
