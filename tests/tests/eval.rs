//! `verispace eval` on one task with untrained checkpoints: the cells it writes as JSON carry
//! the documented fields, the Markdown has its tables, the plot is a PNG, and `--reuse` takes
//! cells from that JSON instead of running them, except those of another selection rule, with
//! augmented candidates, at another temperature or from an ensemble. An ensemble scores by the
//! mean of its members' scores.

use candle_core::Device;
use verispace_cli::eval::{eval, mean_scores, Cell, EvalOptions, Table};
use verispace_common::selection::Selection;
use verispace_common::Action;
use verispace_sim::{EnvConfig, Episode, Task, Variant};
use verispace_tests::fixtures::{random_policy_checkpoint, random_verifier_checkpoint};
use verispace_verifier::model::checkpoint;

#[test]
fn eval_writes_every_cell_as_json_markdown_and_a_plot() {
    let root = std::env::temp_dir().join(format!("verispace-eval-{}", std::process::id()));
    random_policy_checkpoint(&root.join("policy"));
    // The main table needs the full model and the RoboMonkey-style (no-depth) one.
    random_verifier_checkpoint(&root.join("models/verispace"), 0);
    random_verifier_checkpoint(&root.join("models/verispace-no-depth"), 0);
    let options = EvalOptions {
        episodes: 1,
        tables: vec![Table::Main, Table::KScaling],
        tasks: vec![Task::Stack],
        policy: root.join("policy"),
        models: root.join("models"),
        ensemble: Vec::new(),
        temperature: 1.0,
        selection: Selection::Argmax,
        augment: 0,
        ks: vec![1, 2],
        workers: 2,
        json: Some(root.join("eval.json")),
        markdown: Some(root.join("eval.md")),
        plot: Some(root.join("k-scaling.png")),
        reuse: Vec::new(),
        progress: false,
    };
    let report = eval(&options).unwrap();
    // base k=1, medoid k=8, robomonkey k=8, verispace k=8, verispace k=1 and k=2, medoid
    // k=1 and k=2.
    assert_eq!(report.cells.len(), 8, "{:?}", report.cells);
    let cells: Vec<Cell> =
        serde_json::from_str(&std::fs::read_to_string(root.join("eval.json")).unwrap()).unwrap();
    assert_eq!(cells.len(), report.cells.len());
    for (read, measured) in cells.iter().zip(&report.cells) {
        assert_eq!(
            (&read.method, read.k, read.successes),
            (&measured.method, measured.k, measured.successes)
        );
        assert!((read.p50_step_ms - measured.p50_step_ms).abs() < 1e-9);
    }
    let raw: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("eval.json")).unwrap()).unwrap();
    for field in [
        "method",
        "task",
        "k",
        "episodes",
        "successes",
        "success_rate",
        "p50_step_ms",
    ] {
        assert!(raw[0].get(field).is_some(), "{field} missing");
    }
    for c in &cells {
        assert_eq!((c.episodes, c.task.as_str()), (1, "stack"));
        assert!(c.successes <= 1 && c.p50_step_ms > 0.0);
        assert!(c.ci95[0] <= c.success_rate && c.success_rate <= c.ci95[1]);
    }
    let md = std::fs::read_to_string(root.join("eval.md")).unwrap();
    assert!(
        md.contains("### Main table")
            && md.contains("| medoid (k = 8) |")
            && md.contains("| robomonkey (k = 8) |"),
        "{md}"
    );
    assert!(
        md.contains("### k-scaling")
            && md.contains("| verispace (k = 2) |")
            && md.contains("| medoid (k = 2) |"),
        "{md}"
    );
    let png = std::fs::read(root.join("k-scaling.png")).unwrap();
    assert_eq!(&png[..4], b"\x89PNG");

    // The same options, writing nothing.
    let quiet = EvalOptions {
        json: None,
        markdown: None,
        plot: None,
        ..options.clone()
    };
    // With the JSON to reuse, every cell is taken from it: nothing runs, so no verifier is
    // loaded, and the cells are the ones measured.
    let no_models = root.join("no-models");
    let reused = eval(&EvalOptions {
        models: no_models.clone(),
        reuse: vec![root.join("eval.json")],
        ..quiet.clone()
    })
    .unwrap();
    assert_eq!(reused.cells, report.cells);
    // A cell the file lacks (k = 4), or one measured over a different episode count, runs:
    // here it needs the verifier that is absent.
    for (ks, episodes) in [(vec![1, 2, 4], 1), (vec![1, 2], 2)] {
        let err = eval(&EvalOptions {
            models: no_models.clone(),
            reuse: vec![root.join("eval.json")],
            ks,
            episodes,
            ..quiet.clone()
        })
        .unwrap_err();
        assert!(
            format!("{err:#}").contains("no-models/verispace"),
            "{err:#}"
        );
    }
    // Another selection rule, the Gaussian augmentation of the candidates or a sampling
    // temperature other than 1 names the verifier methods' cells after it (each alone is
    // checked where the names are made; the medoid's after the temperature), so only the base
    // policy's cell, which has none of them, is reused and the others run.
    let run = eval(&EvalOptions {
        tables: vec![Table::Main],
        reuse: vec![root.join("eval.json")],
        selection: Selection::GripperMajority,
        augment: 3,
        temperature: 0.5,
        ..quiet.clone()
    })
    .unwrap();
    let methods: Vec<&str> = run.cells.iter().map(|c| c.method.as_str()).collect();
    let suffix = "+temperature-0.5+augmented-3+gripper-majority";
    assert_eq!(
        methods,
        [
            "base".to_string(),
            "medoid+temperature-0.5".to_string(),
            format!("robomonkey{suffix}"),
            format!("verispace{suffix}")
        ]
    );
    assert_eq!(run.cells[0], report.cells[0]);
    assert!(run.cells[1..].iter().all(|c| c.p50_step_ms > 0.0));
    // An ensemble names its verifier cells after its size, so again only the cells of the
    // base policy and the medoid, which have no verifier, are reused; a member set without
    // the checkpoint a table needs is refused, naming it, and so is a directory named twice.
    let more = root.join("more-models");
    random_verifier_checkpoint(&more.join("verispace"), 1);
    let ensemble = |dirs: Vec<std::path::PathBuf>| {
        eval(&EvalOptions {
            tables: vec![Table::Main],
            reuse: vec![root.join("eval.json")],
            ensemble: dirs,
            ..quiet.clone()
        })
    };
    let err = ensemble(vec![more.clone()]).unwrap_err();
    assert!(
        format!("{err:#}").contains("more-models/verispace-no-depth"),
        "{err:#}"
    );
    random_verifier_checkpoint(&more.join("verispace-no-depth"), 1);
    for twice in [vec![root.join("models")], vec![more.clone(), more.clone()]] {
        let err = ensemble(twice).unwrap_err();
        assert!(
            format!("{err:#}").contains("--ensemble") && format!("{err:#}").contains("twice"),
            "{err:#}"
        );
    }
    let run = ensemble(vec![more]).unwrap();
    let methods: Vec<&str> = run.cells.iter().map(|c| c.method.as_str()).collect();
    assert_eq!(
        methods,
        [
            "base",
            "medoid",
            "robomonkey+ensemble-2",
            "verispace+ensemble-2"
        ]
    );
    assert_eq!(run.cells[..2], report.cells[..2]);
    // A file that is not a list of cells is refused, naming the flag and the file.
    let err = eval(&EvalOptions {
        reuse: vec![root.join("eval.md")],
        ..quiet.clone()
    })
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("--reuse") && format!("{err:#}").contains("eval.md"),
        "{err:#}"
    );

    // A table whose checkpoint is missing is refused, naming it.
    let err = eval(&EvalOptions {
        tables: vec![Table::Ablations],
        ..quiet
    })
    .unwrap_err();
    assert!(format!("{err:#}").contains("verispace-no-d3se"), "{err:#}");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn an_ensemble_scores_each_candidate_by_the_mean_of_its_members_scores() {
    let root = std::env::temp_dir().join(format!("verispace-ensemble-{}", std::process::id()));
    random_verifier_checkpoint(&root.join("a"), 1);
    random_verifier_checkpoint(&root.join("b"), 2);
    let a = checkpoint::load(&root.join("a"), &Device::Cpu).unwrap();
    let b = checkpoint::load(&root.join("b"), &Device::Cpu).unwrap();
    let episode = Episode::new(Task::Carrot, Variant::Nominal, 0, &EnvConfig::default());
    let observation = episode.observation("test", &episode.render(), 0);
    let candidates: Vec<Action> = (0..4)
        .map(|i| {
            let x = 0.01 * i as f32;
            Action([x, -x, 0.005, 0.0, 0.0, 0.1 * x, (i % 2) as f32])
        })
        .collect();
    let alone_a = mean_scores(&[&a], &observation, &candidates).unwrap();
    let alone_b = mean_scores(&[&b], &observation, &candidates).unwrap();
    assert_ne!(
        alone_a, alone_b,
        "the two seeds give two different verifiers"
    );
    let both = mean_scores(&[&a, &b], &observation, &candidates).unwrap();
    assert_eq!(both.len(), candidates.len());
    for ((mean, x), y) in both.iter().zip(&alone_a).zip(&alone_b) {
        assert!(
            (mean - (x + y) / 2.0).abs() <= 1e-5,
            "{mean} vs {x} and {y}"
        );
    }
    assert!(mean_scores(&[], &observation, &candidates).is_err());
    std::fs::remove_dir_all(&root).ok();
}
