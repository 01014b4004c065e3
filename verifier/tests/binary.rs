//! The `verispace-verifier` binary's configuration handling.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_verispace-verifier");

#[test]
fn prints_the_effective_config() {
    let out = Command::new(BIN)
        .args(["--set", r#"id="gpu3-r1""#, "--print-config"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains(r#"id = "gpu3-r1""#), "{text}");
}

#[test]
fn refuses_to_start_without_a_checkpoint_or_with_an_unknown_device() {
    let out = Command::new(BIN)
        .args(["--set", r#"http_addr="127.0.0.1:0""#])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no checkpoint configured"));
    let out = Command::new(BIN)
        .args([
            "--set",
            r#"http_addr="127.0.0.1:0""#,
            "--checkpoint",
            "/nonexistent",
            "--device",
            "tpu",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("\"tpu\""),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
