//! The robot-facing test vectors decode and re-encode byte for byte in Python with only
//! `msgpack` (installed by `.ci/run`), so the format is usable without Rust. Costs < 1 s.

use std::process::Command;

#[test]
fn python_reads_and_writes_the_test_vectors() {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/protocol/check_vectors.py"
    );
    let out = Command::new("python3")
        .arg(script)
        .output()
        .expect("python3 runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "check_vectors.py failed (needs `pip install msgpack`):\n{text}"
    );
    assert!(text.contains("5 vectors checked: OK"), "{text}");
}
