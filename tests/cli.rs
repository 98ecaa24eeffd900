//! The `sdr-gain` binary: offline `complete`, `health`, `--help`, and start-up failures that
//! must stop with a clear error and a non-zero exit.

mod common;

use std::{
    io::Write,
    path::{Path, PathBuf},
    process::{Command, Output, Stdio},
};

use common::{TestConfig, pose_json, start};
use serde_json::{Value, json};

/// The binary, with ONNX Runtime found only as the server finds it by itself (`./.venv`).
fn bin() -> Command {
    let mut c = common::process::sdr_gain();
    c.env_remove("ORT_DYLIB_PATH");
    c
}

fn run_with_stdin(mut cmd: Command, stdin: &[u8]) -> Output {
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    child.stdin.take().unwrap().write_all(stdin).unwrap();
    child.wait_with_output().unwrap()
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sdr-gain-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Copies the model directory's files (not its folders, e.g. `validation/`) into `to`.
fn copy_model(to: &Path) {
    for entry in std::fs::read_dir(common::model_dir()).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
    }
}

#[test]
fn complete_reads_a_file_or_stdin_and_prints_the_response() {
    let dir = temp_dir("complete");
    let req = json!({"min_confidence": 0.1, "poses": [pose_json(&[4, 16])]});
    let file = dir.join("req.json");
    std::fs::write(&file, serde_json::to_vec(&req).unwrap()).unwrap();
    let out = bin().arg("complete").arg(&file).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("stdout is the response JSON");
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(common::model_dir().join("manifest.json")).unwrap())
            .unwrap();
    let id = format!(
        "{}@{}",
        manifest["model"]["name"].as_str().unwrap(),
        manifest["model"]["version"].as_str().unwrap()
    );
    assert_eq!(v["model"], id.as_str());
    assert_eq!(v["poses"][0]["imputed"][4], true);
    assert_eq!(v["poses"][0]["imputed"][16], true);

    let mut cmd = bin();
    cmd.args(["complete", "-", "--pretty"]);
    let out = run_with_stdin(cmd, &serde_json::to_vec(&req).unwrap());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v2: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v, v2, "file and stdin give the same answer");

    let mut cmd = bin();
    cmd.arg("complete");
    let out = run_with_stdin(cmd, br#"{"poses": [{"keypoints": [[1, 2, 3]]}]}"#);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("poses[0].keypoints: layout openpose18 needs exactly 18 keypoints"),
        "{err}"
    );
    assert!(
        err.contains("request rejected (invalid_argument)") && !err.contains("configuration"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn startup_errors_say_what_and_where() {
    // Missing model directory.
    let req = serde_json::to_vec(&json!({"poses": [pose_json(&[4])]})).unwrap();
    let mut cmd = bin();
    cmd.args(["complete", "--model-dir", "/nonexistent/model"]);
    let out = run_with_stdin(cmd, &req);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/model/manifest.json"), "{err}");

    // A corrupt ONNX file.
    let dir = temp_dir("corrupt");
    copy_model(&dir);
    let body = dir.join("pose.onnx");
    let mut bytes = std::fs::read(&body).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&body, bytes).unwrap();
    let mut cmd = bin();
    cmd.args(["complete", "--model-dir"]).arg(&dir);
    let out = run_with_stdin(cmd, &req);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pose.onnx") && err.contains("sha256"), "{err}");

    // A manifest of an unknown schema.
    let manifest = dir.join("manifest.json");
    let mut m: Value = serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    m["schema_version"] = json!(99);
    std::fs::write(&manifest, serde_json::to_vec(&m).unwrap()).unwrap();
    let out = bin()
        .args([
            "serve",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
            "--model-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("schema_version 99"), "{err}");

    // Auth tokens that cannot be used: the start stops before anything binds.
    for (file, env, needle) in [
        (
            Some("/nonexistent/tokens"),
            None,
            "cannot read the auth tokens file /nonexistent/tokens",
        ),
        (None, Some("short"), "at least 16 characters"),
    ] {
        let mut cmd = bin();
        cmd.args([
            "serve",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ]);
        if let Some(f) = file {
            cmd.args(["--auth-tokens-file", f]);
        }
        if let Some(e) = env {
            cmd.env("SDR_GAIN_AUTH_TOKENS", e);
        }
        let out = cmd.output().unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{err}");
        assert!(!err.contains("short"), "a token is never printed: {err}");
    }

    // No ONNX Runtime where it was said to be.
    let out = bin()
        .args([
            "serve",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .env(
            "SDR_GAIN_ORT_LIBRARY",
            "/nonexistent/libonnxruntime.so.1.31.1",
        )
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("scripts/setup") && err.contains("onnxruntime==1.31.1"),
        "{err}"
    );

    // CUDA where it cannot load: an error, never a silent CPU fallback.
    let out = bin()
        .args([
            "serve",
            "--provider",
            "cuda",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cuda"), "{err}");

    // A log filter that does not parse is refused, not silently replaced.
    let out = bin()
        .args(["complete", "--log", "sdr_gain=loud", "-"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("SDR_GAIN_LOG") && err.contains("sdr_gain=loud"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn help_documents_every_flag_and_its_environment_variable() {
    let out = bin().arg("serve").arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for var in [
        "SDR_GAIN_HTTP_ADDR",
        "SDR_GAIN_GRPC_ADDR",
        "SDR_GAIN_METRICS_ADDR",
        "SDR_GAIN_MODEL_DIR",
        "SDR_GAIN_PROVIDER",
        "SDR_GAIN_ORT_LIBRARY",
        "SDR_GAIN_INTRA_OP_THREADS",
        "SDR_GAIN_INFERENCE_THREADS",
        "SDR_GAIN_MAX_BATCH",
        "SDR_GAIN_MAX_WAIT_US",
        "SDR_GAIN_QUEUE_CAPACITY",
        "SDR_GAIN_MAX_POSES_PER_REQUEST",
        "SDR_GAIN_MAX_BODY_BYTES",
        "SDR_GAIN_DRAIN_TIMEOUT_MS",
        "SDR_GAIN_LOG_FORMAT",
    ] {
        assert!(help.contains(var), "--help lacks {var}:\n{help}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_command_reports_readiness() {
    let server = start(TestConfig::default()).await;
    let addr = format!("0.0.0.0:{}", server.http.port());
    let out = tokio::task::spawn_blocking(move || {
        bin()
            .args(["health", "--http-addr", &addr])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let port = server.http.port();
    server.stop().await.unwrap();
    let out = tokio::task::spawn_blocking(move || {
        bin()
            .args(["health", "--http-addr", &format!("127.0.0.1:{port}")])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(!out.status.success(), "a stopped server is not ready");
}
