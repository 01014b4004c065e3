//! The simulated robot driving the real fabric over zenoh: every step's action comes back
//! from the coordinator and moves the simulated arm.

use std::time::Duration;

use verispace_sim::robot::FabricRobot;
use verispace_sim::world::{MAX_STEP_TRANSLATION, WORKSPACE_MAX, WORKSPACE_MIN};
use verispace_sim::{EnvConfig, Episode, Task, Variant};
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
            episode.step(&reply.action);
            let after = episode.robot_state().ee_position;
            for i in 0..3 {
                let expected = (before[i]
                    + reply.action.0[i].clamp(-MAX_STEP_TRANSLATION, MAX_STEP_TRANSLATION))
                .clamp(WORKSPACE_MIN[i], WORKSPACE_MAX[i]);
                assert!(
                    (after[i] - expected).abs() < 1e-4,
                    "axis {i}: {} -> {}, action {:?}",
                    before[i],
                    after[i],
                    reply.action
                );
            }
        }
    }
}
