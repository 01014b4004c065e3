//! The `verispace` command's surface.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_verispace");

#[test]
fn lists_its_subcommands() {
    let out = Command::new(BIN).arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("router") && text.contains("bench"), "{text}");
    let out = Command::new(BIN)
        .args(["bench", "fabric", "--help"])
        .output()
        .unwrap();
    assert!(String::from_utf8(out.stdout).unwrap().contains("--json"));
}
