//! `deploy/launch.sh --instruments` brings up a working fabric on free ports (router, sampler,
//! two replicas, coordinator), a robot connected to its router gets verified actions, and a
//! SIGTERM stops every process it started. Costs about 5 s.

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use verispace_tests::harness::{free_port, http_get, TestRobot};

/// A base port with `n` consecutive free ports after it.
fn free_range(n: u16) -> u16 {
    for _ in 0..200 {
        let base = free_port();
        if base < 60000 && (0..n).all(|i| TcpListener::bind(("127.0.0.1", base + i)).is_ok()) {
            return base;
        }
    }
    panic!("no range of {n} free ports");
}

/// Stops the launcher (and, failing that, the processes it reported) even if the test panics.
struct Launcher {
    child: Option<Child>,
    log: PathBuf,
}

impl Launcher {
    fn pids(&self) -> Vec<i32> {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        text.lines()
            .filter_map(|l| l.split("(pid ").nth(1)?.split(',').next()?.parse().ok())
            .collect()
    }

    fn stop(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let mut child = self.child.take()?;
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(status)) = child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = child.kill();
        let _ = child.wait();
        for pid in self.pids() {
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        None
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(5));
    }
}

fn alive(pid: i32) -> bool {
    unsafe { libc::kill(pid, 0) == 0 }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn launcher_starts_a_working_fabric_and_stops_it() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let router_port = free_port();
    let base = free_range(4);
    let dir = std::env::temp_dir().join(format!("verispace-launch-{}-{base}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("launcher.out");
    let child = Command::new("bash")
        .arg(root.join("deploy/launch.sh"))
        .args(["--instruments", "--replicas", "2"])
        .args([
            "--router-port",
            &router_port.to_string(),
            "--http-base-port",
            &base.to_string(),
        ])
        .env("VERISPACE_LOG_DIR", &dir)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut launcher = Launcher {
        child: Some(child),
        log,
    };

    let coordinator = std::net::SocketAddr::from(([127, 0, 0, 1], base));
    let end = Instant::now() + Duration::from_secs(30);
    while http_get(coordinator, "/ready").await.map(|r| r.0) != Some(200) {
        assert!(
            Instant::now() < end,
            "the launched coordinator never became ready"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""client""#).unwrap();
    c.insert_json5(
        "connect/endpoints",
        &format!(r#"["tcp/127.0.0.1:{router_port}"]"#),
    )
    .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    let session = zenoh::open(c).await.unwrap();
    let robot = TestRobot::new(&session, "arm-launch").await;
    let step = robot.first_step(0, Duration::from_secs(20)).await;
    let obs = verispace_tests::harness::test_observation("arm-launch", step, 224, 224);
    let (action, record) = robot.step(&obs, Duration::from_secs(5)).await.unwrap();
    assert!(action.verified);
    let replicas: std::collections::HashSet<_> = record.scored_by.iter().flatten().collect();
    assert_eq!(
        replicas.len(),
        2,
        "both launched replicas score: {:?}",
        record.scored_by
    );
    session.close().await.unwrap();

    let pids = launcher.pids();
    assert_eq!(pids.len(), 5, "router, sampler, two replicas, coordinator");
    let status = launcher
        .stop(Duration::from_secs(15))
        .expect("the launcher exits on SIGTERM");
    assert!(status.success() || status.code().is_some());
    for pid in pids {
        assert!(!alive(pid), "process {pid} outlived the launcher");
    }
}
