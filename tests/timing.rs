//! Quick timings against the design targets (not benchmarks; those come in their own issue).
//! Run: `cargo test --release --test timing -- --ignored --nocapture --test-threads 1`.

mod common;

use std::time::{Duration, Instant};

use common::{TestConfig, person18_missing, pose_json, start};
use sdr_gain::{CompleteRequest, Core, CoreConfig, Metrics, core::Pose, layout::Layout};

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn request(missing: &[usize], n: usize) -> CompleteRequest {
    CompleteRequest {
        layout: Layout::Openpose18,
        min_confidence: 0.0,
        poses: (0..n)
            .map(|_| Pose {
                keypoints: person18_missing(missing),
            })
            .collect(),
    }
}

#[test]
#[ignore = "timing; run explicitly"]
fn in_process_single_pose_and_batched_throughput() {
    let core = Core::new(common::load_model(), CoreConfig::default(), Metrics::new()).unwrap();
    single_pose(&core);
    batched(&core);
}

fn single_pose(core: &Core) {
    for (name, missing) in [
        ("nothing missing (no model run)", &[][..]),
        ("body only (1 session run)", &[4][..]),
        ("head and body (2 session runs)", &[4, 17][..]),
    ] {
        let req = request(missing, 1);
        for _ in 0..500 {
            core.complete_blocking(&req).unwrap();
        }
        let times: Vec<Duration> = (0..5000)
            .map(|_| {
                let t = Instant::now();
                core.complete_blocking(&req).unwrap();
                t.elapsed()
            })
            .collect();
        println!(
            "in-process, one pose, {name}: median {:.1} µs",
            median(times).as_secs_f64() * 1e6
        );
    }
}

fn batched(core: &Core) {
    let req = request(&[4, 17], 512);
    for _ in 0..20 {
        core.complete_blocking(&req).unwrap();
    }
    let rounds = 400;
    let t = Instant::now();
    for _ in 0..rounds {
        core.complete_blocking(&req).unwrap();
    }
    let per_s = (rounds * 512) as f64 / t.elapsed().as_secs_f64();
    println!(
        "in-process, 512 poses a request (head and body), one caller: {:.2} M poses/s",
        per_s / 1e6
    );

    // The inference thread alone: two session runs of 512 rows.
    let model = common::load_model();
    let mut sessions = model.sessions().unwrap();
    let rows = 512;
    let inputs: Vec<(Vec<f32>, Vec<f32>)> = sessions
        .parts
        .iter()
        .map(|p| {
            let n = rows * p.d();
            (
                (0..n).map(|i| (i % 7) as f32 / 7.0).collect(),
                (0..n).map(|i| (i % 3 != 0) as u8 as f32).collect(),
            )
        })
        .collect();
    let mut out = Vec::new();
    let t = Instant::now();
    let rounds = 1000;
    for _ in 0..rounds {
        for (p, (v, m)) in sessions.parts.iter_mut().zip(&inputs) {
            out.clear();
            p.run(v, m, rows, &mut out).unwrap();
        }
    }
    let per_s = (rounds * rows) as f64 / t.elapsed().as_secs_f64();
    println!(
        "inference thread only, batch 512, head + body runs: {:.2} M poses/s",
        per_s / 1e6
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "timing; run explicitly"]
async fn http_single_pose_latency() {
    let server = start(TestConfig::default()).await;
    let client = reqwest::Client::builder().no_proxy().build().unwrap();
    let url = server.url("/v1/complete");
    let body = serde_json::to_vec(&serde_json::json!({"poses": [pose_json(&[4, 17])]})).unwrap();
    let send = || {
        client
            .post(&url)
            .header("content-type", "application/json")
            .body(body.clone())
            .send()
    };
    for _ in 0..500 {
        send().await.unwrap().bytes().await.unwrap();
    }
    let mut times = Vec::new();
    for _ in 0..3000 {
        let t = Instant::now();
        let r = send().await.unwrap();
        assert!(r.status().is_success());
        r.bytes().await.unwrap();
        times.push(t.elapsed());
    }
    println!(
        "HTTP, one pose (head and body), sequential keep-alive client: median {:.1} µs",
        median(times).as_secs_f64() * 1e6
    );
    server.stop().await.unwrap();
}

#[test]
#[ignore = "timing; run explicitly"]
fn session_run_floor() {
    let model = common::load_model();
    let mut sessions = model.sessions().unwrap();
    for p in sessions.parts.iter_mut() {
        let d = p.d();
        let v = vec![0.5f32; d];
        let m: Vec<f32> = (0..d).map(|i| (i % 3 != 0) as u8 as f32).collect();
        let mut out = Vec::new();
        for _ in 0..1000 {
            out.clear();
            p.run(&v, &m, 1, &mut out).unwrap();
        }
        let times: Vec<Duration> = (0..10000)
            .map(|_| {
                out.clear();
                let t = Instant::now();
                p.run(&v, &m, 1, &mut out).unwrap();
                t.elapsed()
            })
            .collect();
        println!(
            "session run, batch 1, d = {d}: median {:.2} µs",
            median(times).as_secs_f64() * 1e6
        );
    }
}
