//! Hot model reload against the real server: `POST /v1/admin/reload` (authenticated) swaps
//! the default model and the paper-architecture model back and forth ten times while clients
//! keep completing poses over HTTP and gRPC, and not one request fails; a bad model is refused
//! with the reason while the old one keeps serving; SIGHUP reloads the real binary's model.

mod common;

use std::{
    collections::BTreeSet,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    time::{Duration, Instant},
};

use common::{
    TestConfig, grpc_client, http_client, metric, metrics_until, model_dir, paper_model_dir,
    pb_pose, pb_request, pose_json, process::Spawned, scrape, start,
};
use sdr_gain::auth::Auth;
use serde_json::{Value, json};
use tonic::Request;

const TOKEN: &str = "reload-token-0123456789";

/// POST /v1/admin/reload with `body`: status and answer.
async fn reload(addr: std::net::SocketAddr, body: Value) -> (u16, Value) {
    let r = http_client()
        .post(format!("http://{addr}/v1/admin/reload"))
        .bearer_auth(TOKEN)
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn ten_reloads_under_load_fail_no_request() {
    let server = start(TestConfig {
        auth: Auth::new([TOKEN], false, false),
        ..TestConfig::default()
    })
    .await;
    let stop = Arc::new(AtomicBool::new(false));
    let mut clients = Vec::new();
    for i in 0..8 {
        let (stop, http, grpc) = (stop.clone(), server.http, server.grpc);
        clients.push(tokio::spawn(async move {
            let mut models = BTreeSet::new();
            let (mut ok, mut failed) = (0u64, Vec::new());
            let client = http_client();
            let mut g = grpc_client(grpc).await;
            while !stop.load(Ordering::Relaxed) {
                if i % 2 == 0 {
                    let r = client
                        .post(format!("http://{http}/v1/complete"))
                        .bearer_auth(TOKEN)
                        .json(&json!({ "poses": [pose_json(&[4, 10])] }))
                        .send()
                        .await;
                    match r {
                        Ok(r) if r.status() == 200 => {
                            let v: Value = r.json().await.unwrap();
                            assert_eq!(v["poses"][0]["imputed"][4], true);
                            models.insert(v["model"].as_str().unwrap().to_string());
                            ok += 1;
                        }
                        Ok(r) => failed.push(format!("HTTP {}", r.status())),
                        Err(e) => failed.push(format!("HTTP {e}")),
                    }
                } else {
                    let mut req = Request::new(pb_request(vec![pb_pose(&[4, 10])]));
                    req.metadata_mut()
                        .insert("x-api-key", TOKEN.parse().unwrap());
                    match g.complete(req).await {
                        Ok(r) => {
                            let r = r.into_inner();
                            assert!(r.poses[0].imputed[4]);
                            models.insert(r.model);
                            ok += 1;
                        }
                        Err(e) => failed.push(format!("gRPC {e:?}")),
                    }
                }
            }
            (ok, failed, models)
        }));
    }
    let started = Instant::now();
    let default_id = server.core.info().id.to_string();
    let mut ids = BTreeSet::new();
    for round in 0..10 {
        tokio::time::sleep(Duration::from_millis(150)).await;
        let dir = if round % 2 == 0 {
            paper_model_dir()
        } else {
            model_dir()
        };
        let (status, v) = reload(server.http, json!({ "model_dir": dir })).await;
        assert_eq!(status, 200, "reload {round}: {v}");
        ids.insert(v["model"].as_str().unwrap().to_string());
        assert_eq!(server.core.info().id.as_ref(), v["model"].as_str().unwrap());
    }
    tokio::time::sleep(Duration::from_millis(150)).await;
    stop.store(true, Ordering::Relaxed);
    let (mut ok, mut failed, mut seen) = (0, Vec::new(), BTreeSet::new());
    for c in clients {
        let (o, f, m) = c.await.unwrap();
        ok += o;
        failed.extend(f);
        seen.extend(m);
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{ok} requests in {secs:.1} s ({:.0} req/s) across 10 reloads, {} failed",
        ok as f64 / secs,
        failed.len()
    );
    assert!(
        failed.is_empty(),
        "failed requests: {:?}",
        &failed[..failed.len().min(10)]
    );
    assert_eq!(ids.len(), 2, "both models served: {ids:?}");
    assert_eq!(seen, ids, "answers came from both models");
    assert!(ids.contains(&default_id));
    let text = scrape(server.http).await;
    assert_eq!(
        metric(&text, "sdr_gain_model_reloads_total{outcome=\"ok\"}"),
        Some(10.0)
    );
    let info: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("sdr_gain_build_info{"))
        .collect();
    assert_eq!(info.len(), 1, "one model in build_info: {info:?}");
    assert!(
        info[0].contains(&format!(
            "model=\"{}\"",
            default_id.split('@').next().unwrap()
        )),
        "{info:?}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_model_is_refused_and_the_old_one_keeps_serving() {
    let server = start(TestConfig {
        auth: Auth::new([TOKEN], false, false),
        ..TestConfig::default()
    })
    .await;
    let before = server.core.info().id.to_string();
    // a copy whose ONNX file does not match its digest
    let dir = std::env::temp_dir().join(format!("sdr-gain-reload-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(model_dir()).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), dir.join(entry.file_name())).unwrap();
        }
    }
    let onnx = dir.join("pose.onnx");
    let mut bytes = std::fs::read(&onnx).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&onnx, bytes).unwrap();
    for (body, needle) in [
        (
            json!({ "model_dir": "/nonexistent/model" }),
            "/nonexistent/model/manifest.json",
        ),
        (json!({ "model_dir": dir }), "sha256"),
        (json!({ "model_dir": 7 }), "model_dir"),
        (json!({ "model": "x" }), "model"),
    ] {
        let (status, v) = reload(server.http, body.clone()).await;
        assert!(status == 422 || status == 400, "{body}: {status} {v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(needle), "{body}: {message}");
        assert_eq!(
            server.core.info().id.as_ref(),
            before,
            "the old model stays"
        );
    }
    let r = http_client()
        .post(format!("http://{}/v1/complete", server.http))
        .bearer_auth(TOKEN)
        .json(&json!({ "poses": [pose_json(&[4])] }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // without a token: 401, nothing reloaded
    let r = http_client()
        .post(format!("http://{}/v1/admin/reload", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let text = scrape(server.http).await;
    assert_eq!(
        metric(&text, "sdr_gain_model_reloads_total{outcome=\"refused\"}"),
        Some(2.0),
        "{text}"
    );
    server.stop().await.unwrap();
    // without authentication there is no admin route at all
    let open = start(TestConfig::default()).await;
    let r = http_client()
        .post(format!("http://{}/v1/admin/reload", open.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    open.stop().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_reloads_the_binarys_model() {
    let mut server = Spawned::start(&[]);
    server.sighup();
    let text = metrics_until(server.http, Duration::from_secs(60), "a reload", |t| {
        metric(t, "sdr_gain_model_reloads_total{outcome=\"ok\"}") == Some(1.0)
    })
    .await;
    assert!(text.contains("sdr_gain_ready 1"));
    let r = http_client()
        .post(format!("http://{}/v1/complete", server.http))
        .json(&json!({ "poses": [pose_json(&[4])] }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "still serving after SIGHUP");
    assert!(server.logs().iter().any(|l| l.contains("model reloaded")));
    server.sigterm();
    assert!(
        server
            .wait_exit(Duration::from_secs(20))
            .await
            .is_some_and(|s| s.success())
    );
}
