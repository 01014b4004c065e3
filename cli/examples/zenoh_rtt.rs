//! A bare zenoh get/reply between two peer processes on loopback, timed back to back and after
//! idle gaps, for the account of the fabric's overhead in `docs/experiments/fabric-latency.md`:
//!
//!     cargo run --release --example zenoh_rtt -- 100
//!
//! The argument is the payload size in bytes. The process spawns a copy of itself as the echo
//! queryable on a free port, then prints the median and 90th percentile of 200 round trips
//! after each idle gap.

use std::time::{Duration, Instant};

use verispace_common::net::ZenohSettings;
use zenoh::query::{ConsolidationMode, QueryTarget};

const KEY: &str = "verispace/example/echo";

/// A loopback peer, opened the way every VeriSpace process opens its session.
async fn open(listen: &str, connect: Option<&str>) -> zenoh::Session {
    ZenohSettings {
        mode: Some("peer".into()),
        listen: vec![listen.into()],
        connect: connect.into_iter().map(String::from).collect(),
        multicast_scouting: Some(false),
        ..ZenohSettings::default()
    }
    .open()
    .await
    .unwrap()
}

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--echo") {
        let endpoint = &args[2];
        let session = open(endpoint, None).await;
        let queryable = session.declare_queryable(KEY).await.unwrap();
        while let Ok(query) = queryable.recv_async().await {
            let payload = query.payload().map(|p| p.to_bytes().into_owned());
            let reply = payload.unwrap_or_default();
            query
                .reply(query.key_expr().clone(), reply)
                .express(true)
                .await
                .unwrap();
        }
        return;
    }
    let size: usize = args
        .get(1)
        .map_or(100, |s| s.parse().expect("payload size in bytes"));
    let endpoint = format!("tcp/127.0.0.1:{}", verispace_cli::launch::free_port());
    let mut echo = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--echo", &endpoint])
        .spawn()
        .unwrap();
    // The echo listens before this process connects; zenoh retries the connection meanwhile.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let session = open("tcp/127.0.0.1:0", Some(&endpoint)).await;
    let querier = session
        .declare_querier(KEY)
        .target(QueryTarget::BestMatching)
        .consolidation(ConsolidationMode::None)
        .express(true)
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let ready = Instant::now() + Duration::from_secs(10);
    loop {
        let replies = querier.get().payload(vec![0u8; size]).await.unwrap();
        if matches!(replies.recv_async().await, Ok(reply) if reply.result().is_ok()) {
            break;
        }
        assert!(
            Instant::now() < ready,
            "the echo process did not answer within 10 s"
        );
    }
    for gap_ms in [0u64, 2, 10] {
        let mut rtt = Vec::new();
        for _ in 0..200 {
            if gap_ms > 0 {
                std::thread::sleep(Duration::from_millis(gap_ms));
            }
            let t = Instant::now();
            let replies = querier.get().payload(vec![0u8; size]).await.unwrap();
            replies.recv_async().await.unwrap();
            rtt.push(t.elapsed().as_secs_f64() * 1e3);
        }
        rtt.sort_by(f64::total_cmp);
        println!(
            "{size} bytes after {gap_ms} ms idle: median {:.3} ms, p90 {:.3} ms",
            rtt[100], rtt[180]
        );
    }
    let _ = echo.kill();
    let _ = echo.wait();
}
