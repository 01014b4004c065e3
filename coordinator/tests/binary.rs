//! The `verispace-coordinator` binary's configuration handling (and, by existing, that cargo
//! builds the binary for the workspace's multi-process tests).

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_verispace-coordinator");

#[test]
fn prints_the_effective_config_with_overrides() {
    let out = Command::new(BIN)
        .args([
            "--set",
            "k=16",
            "--set",
            r#"fallback="first-candidate""#,
            "--print-config",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("k = 16"), "{text}");
    assert!(text.contains(r#"fallback = "first-candidate""#), "{text}");
    assert!(
        text.contains("step_deadline_ms = 1000"),
        "defaults are filled in: {text}"
    );
}

#[test]
fn refuses_unknown_fields_and_out_of_range_k() {
    let out = Command::new(BIN)
        .args(["--set", "deadline=3", "--print-config"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("deadline"));
    let out = Command::new(BIN)
        .args(["--set", "k=0", "--set", r#"http_addr="127.0.0.1:0""#])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("`k`") && err.contains("[1, 64]"), "{err}");
}

#[test]
fn consensus_selection_needs_the_policys_action_ranges() {
    let run = |sets: &[&str]| {
        let mut args = vec!["--set", r#"http_addr="127.0.0.1:0""#];
        for s in sets {
            args.extend(["--set", s]);
        }
        Command::new(BIN).args(&args).output().unwrap()
    };
    let out = run(&[r#"selection="consensus""#]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("action_ranges"), "{err}");
    let out = run(&[
        r#"selection="consensus""#,
        "action_ranges=[0.05, 0.05, 0.0, 1.0, 1.0, 1.0, 1.0]",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("action_ranges[2]"), "{err}");
}
