//! The `verispace-sampler` binary's configuration handling.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_verispace-sampler");

#[test]
fn reads_a_config_file_and_environment_overrides() {
    let dir = std::env::temp_dir().join(format!("verispace-sampler-bin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("sampler.toml");
    std::fs::write(
        &file,
        "id = \"from-file\"\n[policy]\nbackend = \"native\"\n[policy.openvla]\nurl = \"http://10.1.2.3:8000\"\n",
    )
    .unwrap();
    let out = Command::new(BIN)
        .args(["-c", file.to_str().unwrap(), "--print-config"])
        .env("VERISPACE_SAMPLER_CACHE_STEPS", "9")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains(r#"id = "from-file""#)
            && text.contains("http://10.1.2.3:8000")
            && text.contains(r#"backend = "native""#)
            && text.contains(r#"checkpoint = "models/policy-from-scratch""#),
        "{text}"
    );
    assert!(text.contains("cache_steps = 9"), "{text}");
}

#[test]
fn a_missing_config_file_is_named() {
    let out = Command::new(BIN)
        .args(["-c", "/nonexistent/sampler.toml"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/sampler.toml"));
}
