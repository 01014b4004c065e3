//! Starting VeriSpace processes on one machine: a zenoh router, child processes that are
//! killed when their handle drops (also on panic), and readiness polling. Used by the
//! benchmarks, the launcher and the integration tests.

use std::fs::File;
use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use verispace_common::{protocol, Camera, Depth, Intrinsics, Observation, RobotState};

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .expect("bind an ephemeral port")
        .local_addr()
        .expect("addr")
        .port()
}

/// A free loopback address for a process's HTTP endpoints.
pub fn free_http_addr() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], free_port()))
}

/// A zenoh router inside this process, on a free loopback port, with multicast scouting off.
/// The process can use its session as a robot or a client.
pub struct Router {
    pub session: zenoh::Session,
    pub endpoint: String,
}

impl Router {
    pub async fn start() -> Router {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", r#""router""#).unwrap();
        c.insert_json5(
            "listen/endpoints",
            &serde_json::to_string(&[&endpoint]).unwrap(),
        )
        .unwrap();
        c.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        let session = tokio::time::timeout(Duration::from_secs(10), zenoh::open(c))
            .await
            .expect("router start timed out")
            .expect("router start");
        Router { session, endpoint }
    }

    /// The `--set` overrides that join a spawned process to this router as a loopback peer.
    /// Peers learn of each other from the router (gossip) and link directly.
    pub fn overrides(&self) -> Vec<String> {
        vec![
            "--set".into(),
            r#"zenoh.mode="peer""#.into(),
            "--set".into(),
            format!(r#"zenoh.connect=["{}"]"#, self.endpoint),
            "--set".into(),
            r#"zenoh.listen=["tcp/127.0.0.1:0"]"#.into(),
            "--set".into(),
            "zenoh.multicast_scouting=false".into(),
        ]
    }
}

/// The path of a workspace binary: next to the running executable, or one directory up
/// when the executable is a test in `deps/`.
pub fn workspace_bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("current executable");
    let dir = exe.parent().expect("executable directory");
    let candidates = [
        dir.join(name),
        dir.parent().map(|d| d.join(name)).unwrap_or_default(),
    ];
    let found = candidates.iter().find(|p| p.is_file());
    match found {
        Some(p) => p.clone(),
        None => panic!(
            "{name} is missing next to {}: build the workspace binaries first (cargo build --release --workspace)",
            exe.display()
        ),
    }
}

/// A spawned process; killed (SIGKILL) and reaped on drop, also when the caller panics, and
/// the end of its log printed in that case.
pub struct Spawned {
    pub name: String,
    pub http: SocketAddr,
    child: Option<Child>,
    log: PathBuf,
}

impl Spawned {
    /// Starts `bin` with `args`, logging to a file in the temporary directory. `RUST_LOG` for
    /// the child comes from `VERISPACE_CHILD_LOG` (default `info`).
    pub fn start(name: &str, bin: &Path, args: &[String], http: SocketAddr) -> Spawned {
        let dir = std::env::temp_dir().join("verispace-logs");
        std::fs::create_dir_all(&dir).expect("log dir");
        let log = dir.join(format!(
            "{}-{}-{}.log",
            name,
            std::process::id(),
            http.port()
        ));
        let file = File::create(&log).expect("log file");
        let child = Command::new(bin)
            .args(args)
            .env(
                "RUST_LOG",
                std::env::var("VERISPACE_CHILD_LOG").unwrap_or_else(|_| "info".into()),
            )
            .stdin(Stdio::null())
            .stdout(file.try_clone().expect("log file"))
            .stderr(file)
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {}: {e}", bin.display()));
        Spawned {
            name: name.into(),
            http,
            child: Some(child),
            log,
        }
    }

    /// SIGKILL, as a crash would.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Sends SIGTERM and waits up to `timeout` for a clean exit; returns the exit code.
    pub fn terminate(&mut self, timeout: Duration) -> Option<i32> {
        let mut c = self.child.take()?;
        unsafe {
            libc::kill(c.id() as i32, libc::SIGTERM);
        }
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(status)) = c.try_wait() {
                return status.code();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = c.kill();
        let _ = c.wait();
        None
    }

    /// The process id while it runs.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// Whether the process is still running.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.as_mut().map(|c| c.try_wait()), Some(Ok(None)))
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        self.kill();
        if std::thread::panicking() {
            let text = self.log_text();
            let tail: Vec<&str> = text.lines().rev().take(40).collect();
            eprintln!(
                "---- last lines of {} ({}) ----",
                self.name,
                self.log.display()
            );
            for l in tail.iter().rev() {
                eprintln!("{l}");
            }
        }
    }
}

/// GETs `path` from a process's HTTP endpoints; `None` if it does not answer in time.
pub async fn http_get(addr: SocketAddr, path: &str) -> Option<(u16, String)> {
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(2))
        .build()
        .ok()?;
    let resp = client
        .get(format!("http://{addr}{path}"))
        .send()
        .await
        .ok()?;
    let status = resp.status().as_u16();
    Some((status, resp.text().await.ok()?))
}

/// The value of the sample `name{labels}` in Prometheus text, if present.
pub fn metric(text: &str, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find_map(|line| {
            let (series, value) = line.rsplit_once(' ')?;
            let (n, rest) = match series.find('{') {
                Some(i) => (&series[..i], &series[i..]),
                None => (series, ""),
            };
            if n != name {
                return None;
            }
            let all = labels
                .iter()
                .all(|(k, v)| rest.contains(&format!("{k}=\"{v}\"")));
            if all {
                value.parse().ok()
            } else {
                None
            }
        })
}

/// Polls `/ready` until it answers 200; fails when the process exits or `timeout` passes.
pub async fn wait_ready(p: &mut Spawned, timeout: Duration) -> Result<(), String> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if let Some((200, _)) = http_get(p.http, "/ready").await {
            return Ok(());
        }
        if !p.is_running() {
            return Err(format!(
                "{} exited during start-up:\n{}",
                p.name,
                p.log_text()
            ));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Err(format!(
        "{} not ready after {timeout:?}:\n{}",
        p.name,
        p.log_text()
    ))
}

/// A synthetic RGB-D observation of a flat table about 0.6 m in front of a camera looking
/// down, for benchmarks and tests.
pub fn synthetic_observation(robot: &str, step: u64, width: u32, height: u32) -> Observation {
    let pixels = (width * height) as usize;
    let rgb: Vec<u8> = (0..pixels * 3)
        .map(|i| ((i * 7 + step as usize) % 251) as u8)
        .collect();
    let depth: Vec<f32> = (0..pixels)
        .map(|i| 0.6 + 0.0001 * (i % 97) as f32)
        .collect();
    Observation {
        v: protocol::PROTOCOL_VERSION,
        robot: robot.into(),
        step,
        stamp_ns: 1_700_000_000_000_000_000 + step * 200_000_000,
        instruction: "put carrot on plate".into(),
        camera: Camera {
            width,
            height,
            rgb,
            depth: Depth::from_metres(&depth),
            intrinsics: Intrinsics {
                fx: 200.0,
                fy: 200.0,
                cx: width as f32 / 2.0,
                cy: height as f32 / 2.0,
            },
            extrinsics: [
                1.0, 0.0, 0.0, 0.3, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.8, 0.0, 0.0, 0.0, 1.0,
            ],
        },
        wrist_camera: None,
        state: RobotState {
            ee_position: [0.3, 0.0, 0.2],
            ee_orientation: [0.0, 0.0, 0.0, 1.0],
            gripper: 0.8,
        },
    }
}
