//! The load generator (`sdr-gain-load`, the real binary) against the real server (in-process,
//! port 0, real model) over real sockets: every protocol in the open and the closed loop,
//! errors counted by kind (requests the server refuses, a server that is not there), the
//! memory sampler, soak windows, a poses file in the service's request format, bad flags.

// The service's in-process test server and test poses (`tests/common` of the repository).
#[allow(dead_code)]
#[path = "../../tests/common/poses.rs"]
mod poses;
#[allow(dead_code)]
#[path = "../../tests/common/server.rs"]
mod server;

use std::{
    net::SocketAddr,
    path::PathBuf,
    process::{Command, Output},
};

use poses::pose_json;
use serde_json::Value;
use server::{TestConfig, TestServer, holding, repo_root, start};

/// The fixtures the generator sends by default.
fn golden() -> String {
    repo_root()
        .join("tests/fixtures/golden.json")
        .display()
        .to_string()
}

/// A fresh path for a JSON report.
fn out_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "sdr-gain-load-test-{}-{name}.json",
        std::process::id()
    ))
}

/// Runs the built generator with `args` (off the async runtime, so the server keeps serving).
async fn run_load(args: Vec<String>) -> Output {
    tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_sdr-gain-load"))
            .args(&args)
            .output()
            .expect("run sdr-gain-load")
    })
    .await
    .expect("join")
}

/// Runs a short measured load and returns its JSON report (the run must exit 0).
async fn report(name: &str, args: &[&str]) -> Value {
    let json = out_path(name);
    let mut all: Vec<String> = ["--duration", "1", "--warmup", "0.2"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if !args.contains(&"--poses") {
        all.extend(["--poses".to_string(), golden()]);
    }
    all.extend(args.iter().map(|s| s.to_string()));
    all.push("--json".into());
    all.push(json.display().to_string());
    let out = run_load(all).await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{name}: {:?}\n{stdout}\n{stderr}",
        out.status
    );
    assert!(
        stdout.contains("latency µs"),
        "{name}: the table is printed:\n{stdout}"
    );
    let text = std::fs::read_to_string(&json).expect("the report is written");
    let _ = std::fs::remove_file(&json);
    serde_json::from_str(&text).expect("the report is JSON")
}

fn num(v: &Value, path: &str) -> f64 {
    let mut cur = v;
    for key in path.split('.') {
        cur = &cur[key];
    }
    cur.as_f64()
        .unwrap_or_else(|| panic!("{path} is not a number in {v:#}"))
}

/// Every request answered, none failed, percentiles in order.
fn assert_clean(name: &str, r: &Value) {
    let ok = num(r, "requests.ok");
    assert!(ok > 0.0, "{name}: ok > 0: {r:#}");
    assert_eq!(num(r, "requests.errors"), 0.0, "{name}: no errors: {r:#}");
    assert_eq!(num(r, "requests.sent"), ok, "{name}");
    assert_eq!(
        r["requests"]["errors_by_kind"],
        serde_json::json!({}),
        "{name}"
    );
    let l = |q: &str| num(r, &format!("latency_us.{q}"));
    assert!(l("p50") > 0.0, "{name}: latencies are measured");
    let ordered = [l("min"), l("p50"), l("p90"), l("p99"), l("p999"), l("max")];
    assert!(
        ordered.windows(2).all(|w| w[0] <= w[1]),
        "{name}: percentiles ordered: {ordered:?}"
    );
    assert_eq!(num(r, "latency_us.count"), ok, "{name}");
    let k = num(r, "settings.poses_per_request");
    assert!((num(r, "achieved.poses_per_s") - num(r, "achieved.ok_per_s") * k).abs() < 1.0);
}

/// Open loop at 300 req/s (with memory sampling and soak windows) and closed loop over two
/// connections, both clean.
async fn open_and_closed(protocol: &str, server: &TestServer) {
    let (target_flag, target) = match protocol {
        "http" => ("--url", format!("http://{}/v1/complete", server.http)),
        _ => ("--grpc-addr", server.grpc.to_string()),
    };
    let pid = std::process::id().to_string();
    let open = report(
        &format!("{protocol}-open"),
        &[
            "--protocol",
            protocol,
            target_flag,
            &target,
            "--rate",
            "300",
            "--pid",
            &pid,
            "--report-interval",
            "0.5",
        ],
    )
    .await;
    assert_clean(&format!("{protocol} open"), &open);
    assert_eq!(open["settings"]["mode"], "open");
    // The schedule had exactly 300 requests due in the measured second, and all were sent.
    assert_eq!(num(&open, "requests.scheduled"), 300.0, "{open:#}");
    assert_eq!(num(&open, "requests.sent"), 300.0);
    assert!(num(&open, "schedule.lag_us.count") == 300.0);
    assert!(
        num(&open, "rss_mib.start") > 1.0,
        "our own process is the server"
    );
    assert!(num(&open, "rss_mib.max") >= num(&open, "rss_mib.start"));
    assert_eq!(
        open["windows"].as_array().map(Vec::len),
        Some(2),
        "{open:#}"
    );
    assert!(open["drift"]["p50_change_pct"].is_number(), "{open:#}");

    let mut closed_args = vec![
        "--protocol",
        protocol,
        target_flag,
        &target,
        "--connections",
        "2",
    ];
    if protocol != "http" {
        closed_args.extend(["--depth", "2", "--poses-per-request", "16"]);
    }
    let closed = report(&format!("{protocol}-closed"), &closed_args).await;
    assert_clean(&format!("{protocol} closed"), &closed);
    assert_eq!(closed["settings"]["mode"], "closed");
    assert!(closed["schedule"].is_null());
    let peak = num(&closed, "concurrency.peak_in_flight");
    let want = if protocol == "http" { 2.0 } else { 4.0 };
    assert!(
        peak <= want && peak >= 1.0,
        "{protocol}: peak in flight {peak}"
    );
    assert!(num(&closed, "concurrency.connections_opened") >= 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_open_and_closed_loop() {
    let server = start(TestConfig::default()).await;
    open_and_closed("http", &server).await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_unary_open_and_closed_loop() {
    let server = start(TestConfig::default()).await;
    open_and_closed("grpc", &server).await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_stream_open_and_closed_loop() {
    let server = start(TestConfig::default()).await;
    open_and_closed("grpc-stream", &server).await;
    server.stop().await.unwrap();
}

/// The test server takes at most 64 poses per request: 65 are refused, every one, and counted
/// under the protocol's own code.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_requests_are_counted_by_kind() {
    let server = start(TestConfig::default()).await;
    let http = format!("http://{}/v1/complete", server.http);
    let grpc = server.grpc.to_string();
    for (protocol, flag, target, kind) in [
        ("http", "--url", &http, "http_422"),
        ("grpc", "--grpc-addr", &grpc, "grpc_INVALID_ARGUMENT"),
        ("grpc-stream", "--grpc-addr", &grpc, "grpc_INVALID_ARGUMENT"),
    ] {
        let r = report(
            &format!("{protocol}-refused"),
            &[
                "--protocol",
                protocol,
                flag,
                target,
                "--rate",
                "100",
                "--poses-per-request",
                "65",
            ],
        )
        .await;
        let sent = num(&r, "requests.sent");
        assert_eq!(sent, 100.0, "{protocol}: {r:#}");
        assert_eq!(num(&r, "requests.ok"), 0.0, "{protocol}");
        assert_eq!(num(&r, "requests.errors"), sent, "{protocol}");
        assert_eq!(
            r["requests"]["errors_by_kind"],
            serde_json::json!({ kind: 100 }),
            "{protocol}: {r:#}"
        );
        let example = r["requests"]["error_examples"][kind].as_str().unwrap_or("");
        if protocol != "http" {
            assert!(
                example.contains("poses"),
                "{protocol}: the server's message: {example}"
            );
        }
    }
    server.stop().await.unwrap();
}

/// A port nobody listens on: every request fails as a connection error, in both loops.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_absent_server_gives_connect_errors() {
    let closed: SocketAddr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let target = closed.to_string();
    for (protocol, flag, mode) in [
        ("http", "--url", ["--rate", "100"]),
        ("grpc", "--grpc-addr", ["--rate", "100"]),
        ("grpc-stream", "--grpc-addr", ["--connections", "1"]),
    ] {
        let mut args = vec!["--protocol", protocol, flag, &target, "--timeout-ms", "500"];
        args.extend(mode);
        let r = report(&format!("{protocol}-absent"), &args).await;
        assert_eq!(num(&r, "requests.ok"), 0.0, "{protocol}: {r:#}");
        let errors = num(&r, "requests.errors");
        assert!(errors > 0.0, "{protocol}: {r:#}");
        assert_eq!(
            r["requests"]["errors_by_kind"],
            serde_json::json!({ "connect": errors as u64 }),
            "{protocol}: {r:#}"
        );
    }
}

/// Poses in the service's own request format (what POST /v1/complete takes).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_format_poses_file() {
    let server = start(TestConfig::default()).await;
    let file = out_path("request-poses");
    let body = serde_json::json!({
        "layout": "openpose18",
        "min_confidence": 0.1,
        "poses": [pose_json(&[4, 10]), pose_json(&[16, 17])],
    });
    std::fs::write(&file, body.to_string()).unwrap();
    let url = format!("http://{}", server.http);
    let file_arg = file.display().to_string();
    let r = report(
        "request-format",
        &["--url", &url, "--connections", "1", "--poses", &file_arg],
    )
    .await;
    let _ = std::fs::remove_file(&file);
    assert_clean("request format", &r);
    assert_eq!(r["settings"]["poses_format"], "requests");
    assert_eq!(num(&r, "settings.poses_loaded"), 2.0);
    assert_eq!(num(&r, "settings.distinct_requests"), 2.0);
    server.stop().await.unwrap();
}

/// A slow server (every batch waits 100 ms for more work) shows as latency in the open loop,
/// which still sends every request on schedule, while the closed loop just sends fewer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_server_is_latency_in_the_open_loop_not_a_lower_rate() {
    let server = start(holding(std::time::Duration::from_millis(100), 1024)).await;
    let file = out_path("slow-poses");
    let body = serde_json::json!({"poses": [pose_json(&[4, 10])]});
    std::fs::write(&file, body.to_string()).unwrap();
    let (url, poses) = (
        format!("http://{}", server.http),
        file.display().to_string(),
    );
    let open = report(
        "slow-open",
        &["--url", &url, "--rate", "100", "--poses", &poses],
    )
    .await;
    assert_clean("slow open", &open);
    assert_eq!(num(&open, "requests.sent"), 100.0, "{open:#}");
    assert!(num(&open, "latency_us.p50") >= 20_000.0, "{open:#}");
    assert!(num(&open, "latency_us.max") >= 60_000.0, "{open:#}");
    assert!(num(&open, "concurrency.peak_in_flight") >= 4.0, "{open:#}");
    let closed = report(
        "slow-closed",
        &["--url", &url, "--connections", "1", "--poses", &poses],
    )
    .await;
    let _ = std::fs::remove_file(&file);
    assert_clean("slow closed", &closed);
    assert!(num(&closed, "requests.sent") <= 12.0, "{closed:#}");
    assert!(num(&closed, "latency_us.p50") >= 95_000.0, "{closed:#}");
    server.stop().await.unwrap();
}

/// Unusable flags and inputs stop the run before any load, naming the flag.
#[tokio::test]
async fn bad_flags_name_the_flag() {
    let missing = out_path("no-such-file");
    for (args, flag) in [
        (vec!["--rate", "-5"], "--rate"),
        (vec![], "--connections"),
        (vec!["--connections", "2", "--depth", "3"], "--depth"),
        (vec!["--rate", "10", "--pid", "4294967295"], "--pid"),
        (
            vec!["--rate", "10", "--poses", missing.to_str().unwrap()],
            "--poses",
        ),
        (
            vec!["--rate", "10", "--url", "https://127.0.0.1:1"],
            "--url",
        ),
        (vec!["--rate", "10", "--duration", "0"], "--duration"),
    ] {
        let out = run_load(args.iter().map(|s| s.to_string()).collect()).await;
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(flag), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?}: no load was run");
    }
}
