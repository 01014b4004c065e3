//! The fabric with the real VeriSpace model in its replicas: two `verispace-verifier`
//! processes serve a tiny checkpoint with random weights (the real layout, names and
//! tokenizer), and every decision record carries the scores the same model computes
//! in-process. Costs about 10 s.

use std::path::PathBuf;
use std::time::Duration;

use candle_core::Device;
use verispace_common::Action;
use verispace_nn::action_tokenizer::ActionStats;
use verispace_tests::harness::{self, test_observation, Fabric, TestRobot};
use verispace_verifier::model::{checkpoint, text::TextTokenizer, verispace::ModelConfig};

fn tiny_checkpoint() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = TextTokenizer::from_file(&root.join("models/tiny/tokenizer.json"), true).unwrap();
    let stats = ActionStats {
        q01: [-0.03, -0.03, -0.03, -0.2, -0.2, -0.2, 0.0],
        q99: [0.03, 0.03, 0.03, 0.2, 0.2, 0.2, 1.0],
        mask: [true, true, true, true, true, true, false],
    };
    let cfg = ModelConfig::tiny(text.vocab_size());
    let (model, weights) =
        checkpoint::init(cfg, text.clone(), stats.clone(), 0, &Device::Cpu).unwrap();
    let dir = std::env::temp_dir().join(format!("verispace-real-model-{}", std::process::id()));
    checkpoint::save(&dir, &model, &stats, &text, &weights).unwrap();
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_serve_the_verispace_model() {
    let dir = tiny_checkpoint();
    let model = checkpoint::load(&dir, &Device::Cpu).unwrap();
    let mut fabric = Fabric::new().await;
    fabric.start_test_sampler("sampler-a", 1.0).await;
    for r in 0..2 {
        fabric
            .start_verifier(
                &format!("model-{r}"),
                &[format!(r#"checkpoint="{}""#, dir.display())],
            )
            .await;
    }
    fabric
        .start_coordinator(&["k=8", "step_deadline_ms=10000", "sample_timeout_ms=5000"])
        .await;
    fabric.wait_coordinator().await;
    let robot = TestRobot::new(&fabric.router.session, "arm-1").await;
    let first = robot.first_step(0, Duration::from_secs(60)).await;
    for step in first..first + 3 {
        let obs = test_observation("arm-1", step, 224, 224);
        let (action, record) = robot.step(&obs, Duration::from_secs(20)).await.unwrap();
        assert!(action.verified && !record.flags.degraded, "{record:?}");
        let by: std::collections::HashSet<_> = record.scored_by.iter().flatten().collect();
        assert_eq!(by.len(), 2, "both replicas scored");
        let candidates: Vec<Action> = record.candidates.iter().map(|c| Action(*c)).collect();
        let prefix = model.encode_prefix(&obs).unwrap();
        let expected = model.score(&prefix, &candidates).unwrap().scores;
        for (i, (got, want)) in record.scores.iter().zip(&expected).enumerate() {
            let got = got.expect("scored");
            assert!(
                (got - want).abs() <= 1e-3,
                "candidate {i}: fabric {got}, in-process {want}"
            );
        }
        let argmax = harness::argmax(&record.scores);
        assert_eq!(record.chosen, Some(argmax as u32));
    }
}
