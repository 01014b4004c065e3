//! `verispace bench sim`'s base-policy measurement runs exactly the seeds it is given, so the
//! validation seeds that choose among checkpoints never touch the evaluation's, and its report
//! carries the first seed and the average over the tasks.

use std::collections::BTreeMap;

use verispace_cli::bench::sim::{self, EVAL_FIRST_SEED, VALIDATION_FIRST_SEED};
use verispace_sim::{EnvConfig, Task};
use verispace_tests::fixtures::random_policy_checkpoint;

#[test]
fn the_base_policy_runs_the_seeds_it_is_given_and_the_report_averages_the_tasks() {
    let dir = std::env::temp_dir().join(format!("verispace-bench-sim-{}", std::process::id()));
    random_policy_checkpoint(&dir);
    let policy = verispace_nn::policy::load_checkpoint(&dir, &candle_core::Device::Cpu).unwrap();
    let env = EnvConfig::default();
    let mut seen: Vec<(Task, u64)> = Vec::new();
    let success = sim::policy_success(&policy, 1, VALIDATION_FIRST_SEED, &env, |task, seed, _| {
        seen.push((task, seed))
    })
    .unwrap();
    let expected: Vec<(Task, u64)> = Task::ALL
        .into_iter()
        .map(|task| (task, VALIDATION_FIRST_SEED))
        .collect();
    assert_eq!(seen, expected);
    assert!(seen.iter().all(|&(_, seed)| seed < EVAL_FIRST_SEED));
    assert_eq!(success.len(), Task::ALL.len());

    // No expert episodes: only the base policy's fields are under test here.
    let mut report = sim::run(0, &env);
    let rates = BTreeMap::from([
        ("carrot".to_string(), 0.5),
        ("eggplant".to_string(), 0.25),
        ("stack".to_string(), 0.0),
        ("spoon".to_string(), 0.75),
    ]);
    report.set_base(2, VALIDATION_FIRST_SEED, rates);
    let json = serde_json::to_value(&report).unwrap();
    assert_eq!(json["base_first_seed"], VALIDATION_FIRST_SEED);
    assert_eq!(json["base_episodes"], 2);
    assert_eq!(json["base_greedy_average"], 0.375);
    assert_eq!(json["base_greedy_success"]["spoon"], 0.75);
    std::fs::remove_dir_all(&dir).ok();
}
