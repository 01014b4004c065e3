//! `verispace demo` end to end with untrained checkpoints: every process starts, the simulated
//! robot runs both the base and the VeriSpace episodes through the fabric, the sampler's
//! augmentation is on, the coordinator chooses by the consensus rule (which needs the policy's
//! action ranges, read from its checkpoint), the coordinator's `/metrics` is where the demo
//! says, and nothing is left running afterwards.

use std::time::Duration;

use tokio_util::sync::CancellationToken;
use verispace_cli::demo::{demo, DemoOptions};
use verispace_cli::launch::free_http_addr;
use verispace_common::selection::Selection;
use verispace_sim::Task;
use verispace_tests::fixtures::{random_policy_checkpoint, random_verifier_checkpoint};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_runs_base_and_verispace_through_the_fabric_and_stops_everything() {
    let root = std::env::temp_dir().join(format!("verispace-demo-{}", std::process::id()));
    random_policy_checkpoint(&root.join("policy"));
    random_verifier_checkpoint(&root.join("verispace"), 0);
    let metrics = free_http_addr();
    let options = DemoOptions {
        episodes: 1,
        tasks: vec![Task::Carrot],
        policy: root.join("policy"),
        verifier: root.join("verispace"),
        replicas: 2,
        k: 4,
        augment: 3,
        selection: Selection::Consensus,
        metrics,
    };
    let report = tokio::time::timeout(
        Duration::from_secs(300),
        demo(&options, CancellationToken::new()),
    )
    .await
    .expect("the demo finishes")
    .unwrap();
    for run in [&report.base, &report.verispace] {
        assert_eq!(
            run.per_task.get("carrot").map(|r| r.1),
            Some(1),
            "{report:?}"
        );
        assert!(run.steps > 0 && run.p50_step_ms > 0.0, "{report:?}");
        // The coordinator answered every step the robot took and the readiness probe the robot
        // publishes before its first episode.
        assert!(
            run.outcomes.values().sum::<u64>() > run.steps as u64,
            "{report:?}"
        );
        // Nothing fell back. The VeriSpace run's robot counts its steps from 0 again, as the
        // base run's did, and the sampler and the replicas, still running, must not take its
        // steps for the base run's (they did once, and 57 of its 61 steps fell back).
        assert_eq!(run.outcomes["fallback"], 0, "{report:?}");
    }
    // Greedy samples agree, so the augmented sampler answers the base run's steps with the
    // policy's one action, unscored; the random policy's samples at temperature 1 do not.
    assert_eq!(
        report.base.outcomes["skipped"],
        report.base.outcomes.values().sum::<u64>(),
        "{report:?}"
    );
    assert!(report.verispace.outcomes["verified"] > 0, "{report:?}");
    let table = report.table();
    assert!(
        table.contains("| carrot |")
            && table.contains("VeriSpace (k = 4, 2 replicas, augmented from 3 samples, consensus)")
            && table.contains("| steps verified / skipped / degraded / fallback |"),
        "{table}"
    );
    // Every process is gone: the coordinator's port answers no more.
    assert!(
        verispace_cli::launch::http_get(metrics, "/health")
            .await
            .is_none(),
        "the coordinator still answers"
    );

    // A missing checkpoint is refused before anything starts.
    let missing = DemoOptions {
        verifier: root.join("nothing-here"),
        ..options
    };
    let err = demo(&missing, CancellationToken::new()).await.unwrap_err();
    assert!(err.to_string().contains("nothing-here"), "{err}");
    std::fs::remove_dir_all(&root).ok();
}
