//! End to end over real processes: a test robot publishes observations and checks that each
//! action is the argmax of the scores reported in its decision record, and that those scores
//! are the scoring double's own. Covers k = 1, 8, 32 with 1 and 3 replicas (the replicas
//! taking their shares from the sampler's publication, and once from the coordinator's
//! requests), the gripper-majority selection, and the real sampler in front of an OpenVLA REST
//! server. Costs about 25 s.

use std::collections::HashSet;
use std::time::Duration;

use verispace_common::protocol::DecisionRecord;
use verispace_common::selection::{gripper_open, Selection, Selector};
use verispace_common::Action;
use verispace_tests::doubles::{reference_score, scripted_candidate, FakeOpenVla};
use verispace_tests::harness::{self, test_observation, Fabric, Spawned, TestRobot};

const STEPS: u64 = 6;

async fn run_case(k: u32, replicas: usize, early_shares: bool) {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    for r in 0..replicas {
        fabric
            .start_test_replica(&format!("replica-{r}"), 1.0, 0.2)
            .await;
    }
    fabric
        .start_coordinator(&[&format!("k={k}"), &format!("early_shares={early_shares}")])
        .await;
    fabric.wait_coordinator().await;
    fabric
        .wait_metric(
            "verispace_live_replicas",
            &[],
            replicas as f64,
            Duration::from_secs(10),
        )
        .await;

    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let first = robot.first_step(0, Duration::from_secs(20)).await;
    let mut replicas_used = HashSet::new();
    for step in first..first + STEPS {
        let obs = test_observation("arm-1", step, 224, 224);
        let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
        assert_eq!(record.candidates.len(), k as usize, "k = {k}");
        assert!(
            !record.flags.fallback && !record.flags.degraded,
            "{record:?}"
        );
        assert!(action.verified);
        for (i, c) in record.candidates.iter().enumerate() {
            assert_eq!(
                *c,
                scripted_candidate(step, i).0,
                "candidate {i} travels unchanged"
            );
            let expected = reference_score(step, &Action(*c));
            assert_eq!(record.scores[i], Some(expected), "score of candidate {i}");
            replicas_used.insert(record.scored_by[i].clone().expect("scored"));
        }
        let argmax = harness::argmax(&record.scores);
        assert_eq!(record.chosen, Some(argmax as u32));
        assert_eq!(action.action, record.candidates[argmax]);
        assert_eq!(record.action, Some(action.action));
        assert!(record.timings.total_ms > 0.0 && record.timings.sample_ms > 0.0);
    }
    if k as usize >= replicas {
        assert_eq!(
            replicas_used.len(),
            replicas,
            "the candidates are spread over every replica"
        );
    }
    let text = harness::scrape(fabric.coordinator()).await;
    let scored = harness::metric(&text, "verispace_candidates_scored_total", &[]).unwrap();
    assert!(
        scored >= (k as u64 * STEPS) as f64,
        "candidates_scored_total = {scored}"
    );
    // Every step's shares went out when it started and were its first attempts, unless the
    // coordinator sends the candidates itself.
    let early = |outcome| early_shares_total(&text, outcome);
    if early_shares {
        assert!(early("used") >= STEPS as f64, "{text}");
    } else {
        assert_eq!(early("used") + early("dropped"), 0.0);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k1_one_replica() {
    run_case(1, 1, true).await;
}
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k1_three_replicas() {
    run_case(1, 3, true).await;
}
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k8_one_replica() {
    run_case(8, 1, true).await;
}
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k8_three_replicas() {
    run_case(8, 3, true).await;
}
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k8_three_replicas_without_early_shares() {
    run_case(8, 3, false).await;
}
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k32_one_replica() {
    run_case(32, 1, true).await;
}
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k32_three_replicas() {
    run_case(32, 3, true).await;
}

/// Twenty verified steps of a fabric whose coordinator runs with `coordinator_sets` and has
/// `replicas` test replicas: each step's candidates, its decision record and the index chosen.
async fn selected_steps(
    replicas: usize,
    coordinator_sets: &[&str],
) -> Vec<(Vec<Action>, DecisionRecord, usize)> {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    for r in 0..replicas {
        fabric
            .start_test_replica(&format!("replica-{r}"), 1.0, 0.2)
            .await;
    }
    fabric.start_coordinator(coordinator_sets).await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let first = robot.first_step(0, Duration::from_secs(20)).await;
    let mut steps = Vec::new();
    for step in first..first + 20 {
        let obs = test_observation("arm-1", step, 224, 224);
        let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
        assert!(action.verified && !record.flags.degraded, "{record:?}");
        let candidates: Vec<Action> = record.candidates.iter().map(|c| Action(*c)).collect();
        let chosen = record.chosen.expect("a verified step has a choice") as usize;
        steps.push((candidates, record, chosen));
    }
    steps
}

/// With `selection = "gripper-majority"` the coordinator executes the best-scored candidate
/// among those whose gripper command most candidates give: where the argmax closes the gripper
/// against the majority's open, another candidate is sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gripper_majority_selection() {
    let majority = Selector::new(Selection::GripperMajority, None).unwrap();
    let mut overruled = 0;
    for (candidates, record, chosen) in
        selected_steps(1, &["k=8", r#"selection="gripper-majority""#]).await
    {
        // Five of the eight scripted candidates are open.
        assert!(gripper_open(&candidates[chosen]), "{record:?}");
        assert_eq!(Some(chosen), majority.select(&candidates, &record.scores));
        let argmax = harness::argmax(&record.scores);
        if !gripper_open(&candidates[argmax]) {
            assert_ne!(chosen, argmax);
            overruled += 1;
        }
    }
    assert!(overruled > 0, "the argmax was open on every step");
}

/// With `selection = "consensus"` the coordinator executes the candidate whose standardised
/// score less its standardised distance to the others is highest, by the configured action
/// ranges, with the scores of two replicas; on some steps that is not the argmax.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn consensus_selection() {
    let ranges = [0.04, 0.04, 0.04, 1.0, 1.0, 1.0, 1.0];
    let consensus = Selector::new(Selection::Consensus, Some(ranges)).unwrap();
    let sets = [
        "k=8",
        r#"selection="consensus""#,
        &format!("action_ranges={ranges:?}"),
    ];
    let mut overruled = 0;
    for (candidates, record, chosen) in selected_steps(2, &sets).await {
        assert_eq!(
            Some(chosen),
            consensus.select(&candidates, &record.scores),
            "{record:?}"
        );
        if chosen != harness::argmax(&record.scores) {
            overruled += 1;
        }
    }
    assert!(
        overruled > 0,
        "the consensus never differed from the argmax"
    );
}

/// The product sampler binary against a fake OpenVLA REST server, with Gaussian augmentation
/// (`augmentation`, the sampler's `--set` value), `replicas` test replicas and a coordinator
/// asking for `k`.
async fn openvla_fabric(augmentation: &str, replicas: usize, k: u32) -> (FakeOpenVla, Fabric) {
    let server = FakeOpenVla::start().await;
    let mut fabric = Fabric::new().await;
    let http = harness::free_http_addr();
    let mut args = fabric.router.overrides();
    for s in [
        format!(r#"http_addr="{http}""#),
        r#"id="openvla-sampler""#.to_string(),
        format!(
            r#"policy={{backend="openvla",openvla={{url="http://{}"}}}}"#,
            server.addr
        ),
        format!("augmentation={augmentation}"),
    ] {
        args.push("--set".into());
        args.push(s);
    }
    let mut sampler = Spawned::start(
        "openvla-sampler",
        &harness::workspace_bin("verispace-sampler"),
        &args,
        http,
    );
    harness::wait_ready(&mut sampler, harness::START_TIMEOUT).await;
    fabric.samplers.push(sampler);
    for r in 0..replicas {
        fabric
            .start_test_replica(&format!("replica-{r}"), 1.0, 0.2)
            .await;
    }
    fabric.start_coordinator(&[&format!("k={k}")]).await;
    fabric.wait_coordinator().await;
    (server, fabric)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openvla_backend_with_augmentation() {
    let (server, fabric) = openvla_fabric("{initial_samples=5,seed=11}", 1, 16).await;
    let robot = TestRobot::new(&fabric.router.session, "arm-2").await;
    let first = robot.first_step(0, Duration::from_secs(20)).await;
    let before = server.requests.load(std::sync::atomic::Ordering::SeqCst);
    let obs = test_observation("arm-2", first, 224, 224);
    let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
    let after = server.requests.load(std::sync::atomic::Ordering::SeqCst);
    assert_eq!(after - before, 5, "five initial samples per step");
    assert_eq!(
        record.candidates.len(),
        16,
        "initial samples plus Gaussian draws fill k"
    );
    assert!(action.verified);
    let argmax = harness::argmax(&record.scores);
    assert_eq!(record.chosen, Some(argmax as u32));
}

/// Augmentation whose draws all clip to one point gives fewer candidates than `k` (the five
/// initial samples and one draw): the replicas score them from the sampler's publication all
/// the same, the share past the set's end is dropped and nothing is sent twice.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn augmentation_with_fewer_candidates_than_k_keeps_the_early_shares() {
    const STEPS: u64 = 4;
    let (_server, fabric) = openvla_fabric(
        "{initial_samples=5,seed=11,lower=[0,0,0,0,0,0],upper=[0,0,0,0,0,0]}",
        2,
        16,
    )
    .await;
    let robot = TestRobot::new(&fabric.router.session, "arm-3").await;
    let first = robot.first_step(0, Duration::from_secs(20)).await;
    for step in first..first + STEPS {
        let obs = test_observation("arm-3", step, 64, 48);
        let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
        assert_eq!(
            record.candidates.len(),
            6,
            "five initial samples and one draw"
        );
        assert!(action.verified && record.scores.iter().all(|s| s.is_some()));
        // Candidates 0..8 of 16 were replica-0's or replica-1's share (by the rotation);
        // all six of them lie in it.
        let first_scorer = &record.scored_by[0];
        assert!(
            record.scored_by.iter().all(|r| r == first_scorer),
            "{record:?}"
        );
    }
    let text = harness::scrape(fabric.coordinator()).await;
    let early = |outcome| early_shares_total(&text, outcome);
    assert!(early("used") >= STEPS as f64, "{text}");
    assert_eq!(early("dropped"), 0.0, "{text}");
    let redispatched = harness::metric(&text, "verispace_redispatches_total", &[]);
    assert_eq!(redispatched, Some(0.0), "{text}");
    // The replica given the share past the set's end (8..16) found nothing to score: counted
    // as skipped, not as a failure. The last step's may still be on its way.
    let (mut skipped, mut unavailable) = (0.0, 0.0);
    for replica in &fabric.replicas {
        let text = harness::scrape(replica).await;
        let requests = |outcome| {
            harness::metric(
                &text,
                "verispace_verifier_requests_total",
                &[("outcome", outcome)],
            )
            .expect("every outcome is exported")
        };
        skipped += requests("skipped");
        unavailable += requests("unavailable");
    }
    assert!(skipped >= (STEPS - 1) as f64, "{skipped} skipped");
    assert_eq!(unavailable, 0.0);
}

/// The coordinator's `verispace_early_shares_total` of `outcome`, from its metrics text.
fn early_shares_total(text: &str, outcome: &str) -> f64 {
    harness::metric(
        text,
        "verispace_early_shares_total",
        &[("outcome", outcome)],
    )
    .expect("both outcomes are exported")
}
