//! The simulated robot driving the real fabric over zenoh: every step's action comes back
//! from the coordinator and moves the simulated arm, with a scripted sampler and with the real
//! sampler serving the native base policy.

use std::time::Duration;

use verispace_sim::robot::FabricRobot;
use verispace_sim::world::{MAX_STEP_TRANSLATION, WORKSPACE_MAX, WORKSPACE_MIN};
use verispace_sim::{EnvConfig, Episode, Task, Variant};
use verispace_tests::fixtures::random_policy_checkpoint;
use verispace_tests::harness::Fabric;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_simulator_steps_through_the_fabric() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.2).await;
    fabric.start_test_replica("replica-1", 1.0, 0.2).await;
    fabric.start_coordinator(&["k=4"]).await;
    fabric.wait_coordinator().await;
    fabric
        .wait_metric("verispace_live_replicas", &[], 2.0, Duration::from_secs(10))
        .await;

    let robot = FabricRobot::connect(&fabric.router.session, "sim-7")
        .await
        .unwrap();
    // Two episodes, so that the second one's steps follow the first's.
    for (task, seed) in [(Task::Carrot, 5), (Task::Stack, 6)] {
        let mut episode = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
        for _ in 0..4 {
            let before = episode.robot_state().ee_position;
            let reply = robot.step(&episode, Duration::from_secs(10)).await.unwrap();
            assert!(reply.msg.verified, "{:?}", reply.msg);
            assert!(!reply.msg.flags.fallback);
            episode.step(&reply.action());
            let after = episode.robot_state().ee_position;
            for i in 0..3 {
                let expected = (before[i]
                    + reply.action().0[i].clamp(-MAX_STEP_TRANSLATION, MAX_STEP_TRANSLATION))
                .clamp(WORKSPACE_MIN[i], WORKSPACE_MAX[i]);
                assert!(
                    (after[i] - expected).abs() < 1e-4,
                    "axis {i}: {} -> {}, action {:?}",
                    before[i],
                    after[i],
                    reply.action()
                );
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sampler_serves_the_native_base_policy_to_the_simulator() {
    let dir = std::env::temp_dir().join(format!("verispace-native-policy-{}", std::process::id()));
    random_policy_checkpoint(&dir);
    let mut fabric = Fabric::new().await;
    fabric
        .start_sampler(
            "sampler-native",
            &[
                r#"policy.backend="native""#.to_string(),
                format!(r#"policy.native.checkpoint="{}""#, dir.display()),
            ],
        )
        .await;
    fabric.start_test_replica("replica-0", 1.0, 0.2).await;
    fabric.start_coordinator(&["k=4", "temperature=1.0"]).await;
    fabric.wait_coordinator().await;

    let robot = FabricRobot::connect(&fabric.router.session, "sim-8")
        .await
        .unwrap();
    let mut episode = Episode::new(Task::Spoon, Variant::Nominal, 3, &EnvConfig::default());
    let mut seen = std::collections::HashSet::new();
    for _ in 0..3 {
        let reply = robot.step(&episode, Duration::from_secs(20)).await.unwrap();
        assert!(
            reply.msg.verified && !reply.msg.flags.fallback,
            "{:?}",
            reply.msg
        );
        seen.insert(reply.action().0.map(f32::to_bits));
        episode.step(&reply.action());
    }
    assert!(
        seen.len() > 1,
        "sampled actions at temperature 1 vary from step to step"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_episode_runs_through_the_robot_entry_point() {
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    fabric.start_test_replica("replica-0", 1.0, 0.2).await;
    fabric.start_coordinator(&["k=2"]).await;
    fabric.wait_coordinator().await;

    let report =
        std::env::temp_dir().join(format!("verispace-sim-report-{}.json", std::process::id()));
    let config = verispace_sim::Config {
        robot: "sim-9".into(),
        zenoh: verispace_common::net::ZenohSettings {
            mode: Some("peer".into()),
            connect: vec![fabric.router.endpoint.clone()],
            listen: vec!["tcp/127.0.0.1:0".into()],
            multicast_scouting: Some(false),
            ..Default::default()
        },
        tasks: vec![Task::Stack],
        episodes: 1,
        report: Some(report.clone()),
        ..Default::default()
    };
    let summary = verispace_sim::run(config, tokio_util::sync::CancellationToken::new())
        .await
        .unwrap();
    assert_eq!(summary.per_task["stack"].1, 1);
    let episode = &summary.episodes[0];
    assert_eq!(episode.steps, Task::Stack.episode_limit());
    assert_eq!(
        episode.verified_steps, episode.steps,
        "every step was verified"
    );
    assert_eq!(episode.step_ms.len(), episode.steps);
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(written["episodes"][0]["steps"], episode.steps);
    std::fs::remove_file(&report).ok();
}
