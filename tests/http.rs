//! The real server (in-process, port 0, real model, real ONNX Runtime) over real HTTP.

mod common;

use std::{
    collections::BTreeSet,
    sync::OnceLock,
    time::{Duration, Instant},
};

use common::{
    PERSON18, TestConfig, TestServer, holding, http_client, openapi::OpenApi, paper_model_dir,
    person18_missing, pose_json, start,
};
use reqwest::{Client, StatusCode};
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The OpenAPI document that every answer of these tests to a documented route is checked
/// against.
fn api() -> &'static OpenApi {
    static API: OnceLock<OpenApi> = OnceLock::new();
    API.get_or_init(OpenApi::load)
}

/// The route of `url` (`http://host:port/route?query`), if it is one of the API's (a
/// `{parameter}` of a route matches any one path segment).
fn route_of(url: &str) -> Option<&'static str> {
    let path = url
        .splitn(4, '/')
        .nth(3)
        .map_or("", |p| p.split('?').next().unwrap_or(""));
    let segments: Vec<&str> = path.split('/').collect();
    sdr_gain::http::ROUTES.into_iter().find(|r| {
        let template: Vec<&str> = r.trim_start_matches('/').split('/').collect();
        template.len() == segments.len()
            && template
                .iter()
                .zip(&segments)
                .all(|(t, s)| t == s || (t.starts_with('{') && !s.is_empty()))
    })
}

/// `route` with its parameters filled in: the model `server` serves (`{name}`,
/// `{version}`).
fn concrete(route: &str, server: &TestServer) -> String {
    let info = server.core.info();
    route
        .replace("{name}", &info.name)
        .replace("{version}", &info.version)
}

/// The Open Inference Protocol's inference routes.
const OIP_INFER: [&str; 2] = [
    "/v2/models/{name}/infer",
    "/v2/models/{name}/versions/{version}/infer",
];

/// The Open Inference Protocol's model routes answered with GET.
const OIP_MODEL_GETS: [&str; 4] = [
    "/v2/models/{name}",
    "/v2/models/{name}/versions/{version}",
    "/v2/models/{name}/ready",
    "/v2/models/{name}/versions/{version}/ready",
];

/// A good Open Inference Protocol request: one pose (`flat`, OpenPose-18).
fn oip_request(flat: &[f64]) -> Value {
    json!({"inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [1, 18, 3], "data": flat}]})
}

/// Status and body of an answer to `method url`, checked against the document (when the
/// route is one of the API's).
async fn answer(method: &str, url: &str, r: reqwest::Response) -> (StatusCode, Vec<u8>) {
    let status = r.status();
    let body = match route_of(url) {
        Some(route) => api().check_response(method, route, r).await.1,
        None => r.bytes().await.unwrap().to_vec(),
    };
    (status, body)
}

async fn post(url: &str, body: &Value) -> (StatusCode, Value) {
    let r = http_client().post(url).json(body).send().await.unwrap();
    let (status, body) = answer("POST", url, r).await;
    (status, serde_json::from_slice(&body).unwrap())
}

async fn post_raw(url: &str, content_type: Option<&str>, body: Vec<u8>) -> (StatusCode, Value) {
    let mut req = http_client().post(url).body(body);
    if let Some(ct) = content_type {
        req = req.header("content-type", ct);
    }
    let r = req.send().await.unwrap();
    let (status, body) = answer("POST", url, r).await;
    let text = String::from_utf8_lossy(&body);
    let v = serde_json::from_str(&text).unwrap_or_else(|_| panic!("not JSON: {text:?}"));
    (status, v)
}

/// GET `url`, checked against the document.
async fn get(url: &str) -> (StatusCode, Vec<u8>) {
    let r = http_client().get(url).send().await.unwrap();
    answer("GET", url, r).await
}

fn error_of(v: &Value) -> (&str, &str) {
    (
        v["error"]["code"]
            .as_str()
            .unwrap_or_else(|| panic!("no error code in {v}")),
        v["error"]["message"].as_str().unwrap(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn completes_poses_and_keeps_observed_keypoints_exactly() {
    let server = start(TestConfig::default()).await;
    // r_wrist (4), l_knee (12) and l_ear (17) missing: the whole-pose part is completed.
    let missing = [4, 12, 17];
    let odd = [[123.456_789_012_345_67, 400.1000000000001, 0.123456789]];
    let mut pose = person18_missing(&missing);
    pose[3] = Some([odd[0][0], odd[0][1], odd[0][2]]);
    let (status, v) = post(
        &server.url("/v1/complete"),
        &json!({"poses": [{"keypoints": pose}, pose_json(&[])]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    assert_eq!(v["model"], server.core.info().id.as_ref());
    assert_eq!(v["layout"], "openpose18");
    let p = &v["poses"][0];
    let kps = p["keypoints"].as_array().unwrap();
    assert_eq!(kps.len(), 18);
    for (j, kp) in kps.iter().enumerate() {
        let imputed = p["imputed"][j].as_bool().unwrap();
        assert_eq!(imputed, missing.contains(&j), "keypoint {j}");
        let got: Vec<f64> = kp
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        if imputed {
            assert_eq!(got[2], 0.0, "null sent: confidence 0");
            assert!(got[0].is_finite() && got[1].is_finite());
        } else {
            let sent = pose[j].unwrap();
            assert_eq!(
                got,
                sent.to_vec(),
                "observed keypoint {j} must be bit-identical"
            );
        }
    }
    assert_eq!(p["parts"], json!({"pose": {"status": "imputed"}}));
    // Every imputed keypoint has its radii (pixels, 50 % then 90 %), every other keypoint none.
    assert_eq!(v["radius_levels"], json!([0.5, 0.9]));
    let radius = p["radius"].as_array().expect("radius per keypoint");
    assert_eq!(radius.len(), 18);
    for (j, r) in radius.iter().enumerate() {
        if missing.contains(&j) {
            let r: Vec<f64> = r
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            assert_eq!(r.len(), 2, "keypoint {j}");
            assert!(
                0.0 < r[0] && r[0] < r[1] && r[1] < 1000.0,
                "keypoint {j}: {r:?}"
            );
        } else {
            assert!(r.is_null(), "keypoint {j}: observed, no radius");
        }
    }
    // The complete pose skips the model and comes back untouched.
    let q = &v["poses"][1];
    assert_eq!(q["parts"], json!({"pose": {"status": "complete"}}));
    assert!(q["imputed"].as_array().unwrap().iter().all(|b| b == false));
    assert!(q["radius"].as_array().unwrap().iter().all(Value::is_null));
    let want: Vec<Value> = PERSON18.iter().map(|k| json!(k)).collect();
    assert_eq!(q["keypoints"].as_array().unwrap(), &want);
    server.stop().await.unwrap();
}

/// A fully hidden head is placed from the body by the whole-pose model; the paper model,
/// whose head part sees head keypoints only, reports it as not completed (and gives no radii).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hidden_head_comes_from_the_body_with_the_default_model_only() {
    let head = [0, 14, 15, 16, 17];
    let body = json!({"poses": [pose_json(&head)]});
    let server = start(TestConfig::default()).await;
    let (status, v) = post(&server.url("/v1/complete"), &body).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let p = &v["poses"][0];
    assert_eq!(p["parts"]["pose"]["status"], "imputed");
    for j in head {
        assert_eq!(p["imputed"][j], true, "keypoint {j}");
        let kp = &p["keypoints"][j];
        // above the shoulders (image y grows downwards) and near the body
        let (x, y) = (kp[0].as_f64().unwrap(), kp[1].as_f64().unwrap());
        let (sx, sy) = (PERSON18[2][0], PERSON18[2][1]);
        assert!(
            y < sy && (x - sx).abs() < 200.0,
            "keypoint {j} at ({x}, {y}), r_shoulder ({sx}, {sy})"
        );
    }
    server.stop().await.unwrap();

    let paper = start(TestConfig {
        model: common::paper_model_dir(),
        ..TestConfig::default()
    })
    .await;
    let (status, v) = post(&paper.url("/v1/complete"), &body).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let p = &v["poses"][0];
    assert_eq!(p["parts"]["head"]["status"], "too_few_observed");
    assert_eq!(p["parts"]["body"]["status"], "complete");
    assert!(p["imputed"].as_array().unwrap().iter().all(|b| b == false));
    assert!(
        p.get("radius").is_none() && v.get("radius_levels").is_none(),
        "{v}"
    );
    paper.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn layouts_coco17_and_body25() {
    let server = start(TestConfig::default()).await;
    // COCO-17: nose, l_eye, r_eye, l_ear, r_ear, l_shoulder, r_shoulder, ...
    let op = PERSON18;
    let coco_from_op = [0, 15, 14, 17, 16, 5, 2, 6, 3, 7, 4, 11, 8, 12, 9, 13, 10];
    let mut coco: Vec<Value> = coco_from_op.iter().map(|&i| json!(op[i])).collect();
    coco[15] = Value::Null; // l_ankle
    coco[3] = json!([0, 0, 0]); // l_ear, OpenPose-style missing
    let (status, v) = post(
        &server.url("/v1/complete"),
        &json!({"layout": "coco17", "poses": [{"keypoints": coco}]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    assert_eq!(v["layout"], "coco17");
    let p = &v["poses"][0];
    assert_eq!(
        p["keypoints"].as_array().unwrap().len(),
        17,
        "no neck in COCO-17"
    );
    let imputed: Vec<usize> = (0..17).filter(|&j| p["imputed"][j] == true).collect();
    assert_eq!(imputed, vec![3, 15]);
    assert_eq!(p["keypoints"][3][2], 0.0);

    // BODY_25: mid_hip (8) and feet (19-24) are passed through, never completed.
    let mut body25: Vec<Value> = vec![Value::Null; 25];
    let b25_from_op = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17];
    let targets = [
        0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18,
    ];
    for (t, s) in targets.iter().zip(b25_from_op) {
        body25[*t] = json!(op[s]);
    }
    body25[8] = json!([0.0, 0.0, 0.0]); // mid_hip missing: stays as sent
    body25[10] = Value::Null; // r_knee missing: completed
    body25[19] = json!([181.5, 640.25, 0.6]);
    let (status, v) = post(
        &server.url("/v1/complete"),
        &json!({"layout": "body25", "poses": [{"keypoints": body25.clone()}]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let p = &v["poses"][0];
    assert_eq!(p["keypoints"].as_array().unwrap().len(), 25);
    let imputed: Vec<usize> = (0..25).filter(|&j| p["imputed"][j] == true).collect();
    assert_eq!(imputed, vec![10]);
    assert_eq!(p["keypoints"][8], json!([0.0, 0.0, 0.0]));
    assert_eq!(p["keypoints"][19], json!([181.5, 640.25, 0.6]));
    for j in 20..25 {
        assert_eq!(p["keypoints"][j], Value::Null);
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpose_documents_are_completed_in_place() {
    let server = start(TestConfig::default()).await;
    let mut flat: Vec<Value> = Vec::new();
    for (j, k) in PERSON18.iter().enumerate() {
        if j == 9 || j == 10 {
            flat.extend([json!(0), json!(0), json!(0)]); // r_knee, r_ankle missing
        } else if j == 0 {
            flat.extend([json!(169), json!(345), json!(0.9)]); // integers stay integers
        } else {
            flat.extend(k.iter().map(|x| json!(x)));
        }
    }
    let doc = json!({"version": 1.3, "people": [
        {"person_id": [-1], "pose_keypoints_2d": flat, "face_keypoints_2d": [], "hand_left_keypoints_2d": []}
    ], "part_candidates": []});
    let (status, v) = post(&server.url("/v1/openpose?layout=openpose18"), &doc).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    assert_eq!(v["version"], 1.3);
    assert_eq!(v["part_candidates"], json!([]));
    let person = &v["people"][0];
    assert_eq!(person["person_id"], json!([-1]));
    assert_eq!(person["face_keypoints_2d"], json!([]));
    let out = person["pose_keypoints_2d"].as_array().unwrap();
    assert_eq!(out.len(), 54);
    assert_eq!(&out[0..3], &[json!(169), json!(345), json!(0.9)]);
    let flags: Vec<bool> = person["pose_keypoints_2d_imputed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_bool().unwrap())
        .collect();
    assert_eq!(flags.iter().filter(|f| **f).count(), 2);
    assert!(flags[9] && flags[10]);
    assert!(
        out[27].as_f64().unwrap().is_finite() && out[27] != json!(0),
        "r_knee x filled: {person}"
    );
    assert_eq!(out[29], json!(0), "imputed confidence is the sent one");
    // radii, flat like the keypoints: (r50, r90) per keypoint, 0 where not imputed
    assert_eq!(v["pose_keypoints_2d_radius_levels"], json!([0.5, 0.9]));
    let radius: Vec<f64> = person["pose_keypoints_2d_radius"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(radius.len(), 36);
    for j in 0..18 {
        let (r50, r90) = (radius[2 * j], radius[2 * j + 1]);
        if flags[j] {
            assert!(0.0 < r50 && r50 < r90, "keypoint {j}: {r50} {r90}");
        } else {
            assert_eq!((r50, r90), (0.0, 0.0), "keypoint {j}");
        }
    }

    // No people: a normal OpenPose frame, returned as is.
    let empty = json!({"version": 1.3, "people": []});
    let (status, v) = post(&server.url("/v1/openpose"), &empty).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(v, empty);

    // Errors name OpenPose's fields.
    let bad = json!({"people": [{"pose_keypoints_2d": [1, 2, 3]}]});
    let (status, v) = post(&server.url("/v1/openpose?layout=body25"), &bad).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let (_, msg) = error_of(&v);
    assert!(
        msg.contains("people[0].pose_keypoints_2d") && msg.contains("75 numbers"),
        "{msg}"
    );
    let mut neg = doc.clone();
    neg["people"][0]["pose_keypoints_2d"][4] = json!(-5);
    let (status, v) = post(&server.url("/v1/openpose"), &neg).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        error_of(&v)
            .1
            .starts_with("people[0].pose_keypoints_2d[4]:"),
        "{v}"
    );
    let (status, v) = post(&server.url("/v1/openpose?layout=coco18"), &doc).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(error_of(&v).1.contains("unknown layout"), "{v}");
    // A misspelt parameter would leave the threshold at 0: refused, and named.
    let (status, v) = post(&server.url("/v1/openpose?min_confidance=0.3"), &doc).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let msg = error_of(&v).1;
    assert!(
        msg.starts_with("query:") && msg.contains("min_confidance"),
        "{msg}"
    );
    // A document that names `people` twice is refused, not completed for the last alone.
    let twice = format!(r#"{{"people": [], "people": {}}}"#, doc["people"]);
    let (status, v) = post_raw(
        &server.url("/v1/openpose"),
        Some("application/json"),
        twice.into_bytes(),
    )
    .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert!(
        error_of(&v)
            .1
            .contains(r#"the key "people" is given more than once"#),
        "{v}"
    );
    // The settings are checked whether or not the frame has people.
    for q in ["min_confidence=-5", "min_confidence=nan", "layout=coco18"] {
        let (status, v) = post(&server.url(&format!("/v1/openpose?{q}")), &empty).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{q}: {v}");
    }
    let (status, _) = post(&server.url("/v1/openpose"), &json!({"version": 1})).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_gets_a_clear_4xx_and_nothing_else_is_disturbed() {
    let cfg = TestConfig {
        max_poses: 4,
        max_body_bytes: 16 * 1024,
        ..TestConfig::default()
    };
    let server = start(cfg).await;
    let url = server.url("/v1/complete");
    let good = json!({"poses": [pose_json(&[3])]});

    let mut short = pose_json(&[]);
    short["keypoints"].as_array_mut().unwrap().pop();
    let nan_like = br#"{"poses": [{"keypoints": [[1e400, 2, 0.5]]}]}"#.to_vec();
    let mut negative = pose_json(&[]);
    negative["keypoints"][5] = json!([-3.0, 10.0, 0.9]);
    let mut absurd = pose_json(&[]);
    absurd["keypoints"][6] = json!([10.0, 2.0e6, 0.9]);
    let mut two = pose_json(&[]);
    two["keypoints"][2] = json!([1.0, 2.0]);
    let cases: Vec<(&str, Value, StatusCode, &str, &str)> = vec![
        (
            "wrong count",
            json!({"poses": [short]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses[0].keypoints: layout openpose18 needs exactly 18 keypoints, got 17",
        ),
        (
            "wrong count for layout",
            json!({"layout": "body25", "poses": [pose_json(&[])]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "body25 needs exactly 25",
        ),
        (
            "negative",
            json!({"poses": [negative]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses[0].keypoints[5][0]: x must be in [0, 1e6] pixels",
        ),
        (
            "absurd",
            json!({"poses": [absurd]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses[0].keypoints[6][1]: y must be in [0, 1e6] pixels",
        ),
        (
            "two numbers",
            json!({"poses": [two]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses[0].keypoints[2]",
        ),
        (
            "unknown layout",
            json!({"layout": "coco18", "poses": [pose_json(&[])]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "layout: unknown variant `coco18`",
        ),
        (
            "empty",
            json!({"poses": []}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses: must contain at least one pose",
        ),
        (
            "too many",
            json!({"poses": vec![pose_json(&[]); 5]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses: at most 4 poses per request, got 5",
        ),
        (
            "unknown field",
            json!({"poses": [pose_json(&[])], "min_confidnce": 0.2}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "min_confidnce",
        ),
        (
            "unknown pose field",
            json!({"poses": [pose_json(&[]), {"keypoints": pose_json(&[])["keypoints"], "box": [1, 2, 3, 4]}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses[1].box: unknown field `box`, expected `keypoints` or `bbox`",
        ),
        (
            "min_confidence",
            json!({"poses": [pose_json(&[])], "min_confidence": -1}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "min_confidence: must be a finite number",
        ),
        (
            "string coordinate",
            json!({"poses": [{"keypoints": [["a", 1, 1]]}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_argument",
            "poses[0].keypoints[0]",
        ),
    ];
    for (name, body, status, code, needle) in cases {
        let (got, v) = post(&url, &body).await;
        assert_eq!(got, status, "{name}: {v}");
        let (c, msg) = error_of(&v);
        assert_eq!(c, code, "{name}: {msg}");
        assert!(
            msg.contains(needle),
            "{name}: {msg:?} should contain {needle:?}"
        );
    }

    type RawCase<'a> = (&'a str, Option<&'a str>, Vec<u8>, StatusCode, &'a str);
    let raw_cases: Vec<RawCase> = vec![
        (
            "overflow to inf",
            Some("application/json"),
            nan_like,
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "bad JSON",
            Some("application/json"),
            b"{\"poses\": [".to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "NaN literal",
            Some("application/json"),
            br#"{"poses": [{"keypoints": [[NaN, 1, 1]]}]}"#.to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "bad UTF-8",
            Some("application/json"),
            b"{\"layout\": \"\xc3\x28\", \"poses\": []}".to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "trailing data",
            Some("application/json"),
            b"{\"poses\": []} {}".to_vec(),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "no content type",
            None,
            serde_json::to_vec(&good).unwrap(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            "text content type",
            Some("text/plain"),
            serde_json::to_vec(&good).unwrap(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            "too large",
            Some("application/json"),
            vec![b' '; 20 * 1024],
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
        ),
    ];
    for (name, ct, body, status, code) in raw_cases {
        let (got, v) = post_raw(&url, ct, body).await;
        assert_eq!(got, status, "{name}: {v}");
        assert_eq!(error_of(&v).0, code, "{name}: {v}");
    }
    let (status, v) = post_raw(
        &server.url("/v1/nope"),
        Some("application/json"),
        b"{}".to_vec(),
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND, "{v}");
    let r = http_client().get(&url).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED);

    // A body that stops half-way (the client hangs up) must not hurt anyone either.
    let mut tcp = tokio::net::TcpStream::connect(server.http).await.unwrap();
    tcp.write_all(b"POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 1000\r\n\r\n{\"poses\": [")
        .await
        .unwrap();
    drop(tcp);

    // The server is still healthy and answers good requests.
    let (status, v) = post(&url, &good).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let metrics = http_client()
        .get(server.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains(
            "sdr_gain_requests_total{outcome=\"invalid\",route=\"/v1/complete\",transport=\"http\"}"
        ),
        "{metrics}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_readiness_models_openapi_and_metrics() {
    // The paper model: its two parts make the per-part metrics distinguishable.
    let server = start(TestConfig {
        model: common::paper_model_dir(),
        ..TestConfig::default()
    })
    .await;
    let c = http_client();
    let r = c.get(server.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let r = c.get(server.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r.headers().contains_key("x-request-id"));
    let r = c
        .get(server.url("/readyz"))
        .header("x-request-id", "abc-123")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["x-request-id"], "abc-123");

    let models: Value = c
        .get(server.url("/v1/models"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let m = &models["models"][0];
    assert_eq!(m["name"], server.core.info().name.as_str());
    assert_eq!(m["id"], server.core.info().id.as_ref());
    assert_eq!(m["provider"], "cpu");
    assert_eq!(m["layout"], "openpose18");
    assert_eq!(m["batching"]["max_batch"], 512);
    assert_eq!(m["parts"][0]["name"], "head");
    let openapi: Value = c
        .get(server.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(openapi["openapi"], "3.0.3");
    assert!(openapi["paths"]["/v1/complete"]["post"].is_object());

    let (status, _) = post(
        &server.url("/v1/complete"),
        &json!({"poses": [pose_json(&[0, 9]), pose_json(&[0, 14, 15, 16, 17])]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    let text = c
        .get(server.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for needle in [
        "sdr_gain_request_duration_seconds_bucket{route=\"/v1/complete\",transport=\"http\",le=\"0.000001\"}",
        "sdr_gain_request_duration_seconds_count{route=\"/v1/complete\",transport=\"http\"} 1",
        "sdr_gain_requests_total{outcome=\"ok\",route=\"/v1/complete\",transport=\"http\"} 1",
        "sdr_gain_stage_duration_seconds_count{stage=\"queue_wait\"} 1",
        "sdr_gain_stage_duration_seconds_count{stage=\"preprocess\"} 1",
        "sdr_gain_stage_duration_seconds_count{stage=\"inference\"} 1",
        "sdr_gain_stage_duration_seconds_count{stage=\"postprocess\"} 1",
        "sdr_gain_batch_size_poses_count{part=\"body\"} 1",
        "sdr_gain_batch_size_poses_count{part=\"head\"} 1",
        "sdr_gain_batch_size_poses_sum{part=\"body\"} 1",
        "sdr_gain_queue_depth 0",
        "sdr_gain_poses_total{outcome=\"imputed\"} 1",
        "sdr_gain_poses_total{outcome=\"incomplete\"} 1",
        "sdr_gain_parts_total{part=\"head\",status=\"too_few_observed\"} 1",
        "sdr_gain_keypoints_imputed_total{part=\"body\"} 1",
        "sdr_gain_keypoints_imputed_total{part=\"head\"} 1",
        &format!(
            "sdr_gain_build_info{{model=\"{}\",model_version=\"{}\",provider=\"cpu\"",
            server.core.info().name,
            server.core.info().version
        ),
        "sdr_gain_ready 1",
        "# TYPE sdr_gain_request_duration_seconds histogram",
    ] {
        assert!(text.contains(needle), "metrics lack {needle}:\n{text}");
    }
    server.stop().await.unwrap();
}

/// A pose's `bbox`: accepted and checked with every model, read by a model with the `box`
/// input only; `/v1/models` says which parts read it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bbox_is_checked_and_given_to_a_model_that_reads_it() {
    let server = start(TestConfig::default()).await;
    let url = server.url("/v1/complete");
    let (status, models) = get(&server.url("/v1/models")).await;
    assert_eq!(status, StatusCode::OK);
    let models: Value = serde_json::from_slice(&models).unwrap();
    assert_eq!(models["models"][0]["parts"][0]["uses_bbox"], true);
    // the default model reads the box: with one its imputed keypoints move (the observed ones
    // stay as sent); a null box is no box
    let mut with_box = pose_json(&[4, 12]);
    with_box["bbox"] = json!([105.0, 325.0, 200.0, 625.0]);
    let mut null_box = pose_json(&[4, 12]);
    null_box["bbox"] = Value::Null;
    let (status, v) = post(
        &url,
        &json!({"poses": [with_box, null_box, pose_json(&[4, 12])]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    assert_eq!(v["poses"][1], v["poses"][2]);
    assert_eq!(v["poses"][0]["imputed"], v["poses"][2]["imputed"]);
    for j in [4, 12] {
        assert_ne!(
            v["poses"][0]["keypoints"][j], v["poses"][2]["keypoints"][j],
            "keypoint {j} did not move with the box"
        );
    }
    for j in (0..18).filter(|j| ![4, 12].contains(j)) {
        assert_eq!(v["poses"][0]["keypoints"][j], v["poses"][2]["keypoints"][j]);
    }
    let bad = |bbox: Value| json!({"poses": [{"keypoints": person18_missing(&[4]), "bbox": bbox}]});
    for (body, needle) in [
        (
            bad(json!([200.0, 325.0, 105.0, 625.0])),
            "poses[0].bbox: x_max must be greater than x_min, got 200 and 105",
        ),
        (
            bad(json!([105.0, 625.0, 200.0, 625.0])),
            "poses[0].bbox: y_max must be greater than y_min, got 625 and 625",
        ),
        (
            bad(json!([-1.0, 325.0, 200.0, 625.0])),
            "poses[0].bbox[0]: x_min must be in [0, 1e6] pixels, got -1",
        ),
        (
            bad(json!([105.0, 325.0, 200.0, 2e6])),
            "poses[0].bbox[3]: y_max must be in [0, 1e6] pixels",
        ),
        (
            bad(json!([105.0, 325.0, 200.0])),
            "poses[0].bbox: a bbox must be [x_min, y_min, x_max, y_max] (four numbers) or null, \
             got 3 numbers",
        ),
        (
            bad(json!([105.0, 325.0, 200.0, 625.0, 1.0])),
            "poses[0].bbox: a bbox must be [x_min, y_min, x_max, y_max] (four numbers) or null, \
             got more than 4",
        ),
        (bad(json!("wide")), "poses[0].bbox"),
    ] {
        let (status, v) = post(&url, &body).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
        let (code, message) = error_of(&v);
        assert_eq!(code, "invalid_argument");
        assert!(
            message.starts_with(needle),
            "{message:?} should start with {needle:?}"
        );
    }
    server.stop().await.unwrap();

    // the paper model reads no box: with one the answer is the same as without
    let server = start(TestConfig {
        model: common::paper_model_dir(),
        ..TestConfig::default()
    })
    .await;
    let (_, models) = get(&server.url("/v1/models")).await;
    let models: Value = serde_json::from_slice(&models).unwrap();
    assert!(
        models["models"][0]["parts"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["uses_bbox"] == false)
    );
    let mut with_box = pose_json(&[4, 12]);
    with_box["bbox"] = json!([105.0, 325.0, 200.0, 625.0]);
    let (status, v) = post(
        &server.url("/v1/complete"),
        &json!({"poses": [with_box, pose_json(&[4, 12])]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
    assert_eq!(v["poses"][0], v["poses"][1]);
    server.stop().await.unwrap();

    // a model with the box input: the box reaches it (its missing keypoints come out at the
    // box's first corner)
    let dir = common::onnx::write_box_model("http-box", &common::onnx::BoxModel::default());
    let server = start(TestConfig {
        model: dir.clone(),
        ..TestConfig::default()
    })
    .await;
    let (_, models) = get(&server.url("/v1/models")).await;
    let models: Value = serde_json::from_slice(&models).unwrap();
    assert_eq!(models["models"][0]["parts"][0]["uses_bbox"], true);
    let legs = [9, 10, 12, 13];
    let mut pose = pose_json(&legs);
    pose["bbox"] = json!([101.5, 322.25, 205.0, 630.0]);
    let (status, v) = post(&server.url("/v1/complete"), &json!({"poses": [pose]})).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    for j in legs {
        let k = &v["poses"][0]["keypoints"][j];
        let (x, y) = (k[0].as_f64().unwrap(), k[1].as_f64().unwrap());
        assert!(
            (x - 101.5).abs() < 1e-2 && (y - 322.25).abs() < 1e-2,
            "keypoint {j} at ({x}, {y})"
        );
    }
    server.stop().await.unwrap();
    std::fs::remove_dir_all(dir).ok();
}

/// `GET /demo`: the page, with a policy that allows nothing from another origin.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_page_is_served_with_its_content_security_policy() {
    let server = start(TestConfig::default()).await;
    let r = http_client().get(server.url("/demo")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let h = r.headers().clone();
    assert_eq!(h["content-type"], "text/html; charset=utf-8");
    assert_eq!(h["x-content-type-options"], "nosniff");
    let csp = h["content-security-policy"].to_str().unwrap();
    assert_eq!(csp, sdr_gain::http::demo::content_security_policy());
    assert!(
        csp.starts_with("default-src 'self'; script-src 'sha256-"),
        "{csp}"
    );
    let (_, body) = answer("GET", &server.url("/demo"), r).await;
    assert_eq!(String::from_utf8(body).unwrap(), sdr_gain::http::demo::PAGE);
    let (_, index) = get(&server.url("/")).await;
    let index: Value = serde_json::from_slice(&index).unwrap();
    assert!(
        index["endpoints"]
            .as_array()
            .unwrap()
            .contains(&json!("GET /demo"))
    );
    server.stop().await.unwrap();
}

/// The OpenAPI document (`docs/openapi.json`) names every route of the API and no other, is
/// served with the package's version, and every answer it documents is checked against a
/// live one (status, content type, body schema): 200, 400, 413, 415 and 422 on an idle
/// server, 429 and 503 on one that holds its only admitted pose and then drains, 401 on one
/// with authentication on. Only 500 cannot be provoked from outside.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_document_matches_every_route() {
    let documented: BTreeSet<&str> = api().doc()["paths"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    let routes: BTreeSet<&str> = sdr_gain::http::ROUTES.into_iter().collect();
    assert_eq!(documented, routes, "docs/openapi.json paths vs the router");

    let server = start(TestConfig::default()).await;
    for (_, route, _) in api()
        .documented()
        .into_iter()
        .filter(|(method, _, status)| method == "GET" && status == "200")
    {
        let (status, _) = get(&server.url(&concrete(&route, &server))).await;
        assert_eq!(status, StatusCode::OK, "{route}");
    }
    let (_, served) = get(&server.url("/openapi.json")).await;
    let served: Value = serde_json::from_slice(&served).unwrap();
    assert_eq!(served["info"]["version"], env!("CARGO_PKG_VERSION"));

    let mut flat = Vec::new();
    for (j, k) in PERSON18.iter().enumerate() {
        flat.extend(if j == 3 { [0.0; 3] } else { *k });
    }
    let good = [
        ("/v1/complete", json!({"poses": [pose_json(&[3])]})),
        (
            "/v1/openpose",
            json!({"version": 1.3, "people": [{"pose_keypoints_2d": flat}]}),
        ),
    ];
    let invalid = [
        (
            "/v1/complete",
            json!({"poses": [{"keypoints": [[1, 2, 0.5]]}]}),
        ),
        (
            "/v1/openpose",
            json!({"people": [{"pose_keypoints_2d": [1, 2, 0.5]}]}),
        ),
    ];
    let too_large = vec![b' '; 300 * 1024];
    for ((route, good), (_, invalid)) in good.iter().zip(&invalid) {
        let url = server.url(route);
        let json = Some("application/json");
        let good = serde_json::to_vec(good).unwrap();
        for (content_type, body, want) in [
            (json, good.clone(), StatusCode::OK),
            (json, b"{".to_vec(), StatusCode::BAD_REQUEST),
            (json, too_large.clone(), StatusCode::PAYLOAD_TOO_LARGE),
            (Some("text/plain"), good, StatusCode::UNSUPPORTED_MEDIA_TYPE),
            (
                json,
                serde_json::to_vec(invalid).unwrap(),
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
        ] {
            let (status, v) = post_raw(&url, content_type, body).await;
            assert_eq!(status, want, "{route}: {v}");
        }
    }
    // the Open Inference Protocol's: 400 for any bad request, 404 for a model not served
    let mut bad_shape = oip_request(&flat);
    bad_shape["inputs"][0]["shape"] = json!([1, 17, 3]);
    for route in OIP_INFER {
        let url = server.url(&concrete(route, &server));
        let json = Some("application/json");
        for (body, want) in [
            (
                serde_json::to_vec(&oip_request(&flat)).unwrap(),
                StatusCode::OK,
            ),
            (b"{".to_vec(), StatusCode::BAD_REQUEST),
            (
                serde_json::to_vec(&bad_shape).unwrap(),
                StatusCode::BAD_REQUEST,
            ),
            (too_large.clone(), StatusCode::PAYLOAD_TOO_LARGE),
        ] {
            let (status, v) = post_raw(&url, json, body).await;
            assert_eq!(status, want, "{route}: {v}");
        }
        let unknown = server.url(&route.replace("{name}", "nope").replace("{version}", "1"));
        let (status, v) = post(&unknown, &oip_request(&flat)).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{route}: {v}");
    }
    for route in OIP_MODEL_GETS {
        // an unknown version of the model served, or an unknown model
        let unknown = if route.contains("{version}") {
            concrete(&route.replace("{version}", "0.0.0"), &server)
        } else {
            route.replace("{name}", "nope")
        };
        let (status, _) = get(&server.url(&unknown)).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{route}");
    }
    server.stop().await.unwrap();

    // Capacity 1 pose, and the inference thread holds the first job for a second.
    let mut server = start(holding(Duration::from_millis(1000), 1)).await;
    let held = tokio::spawn({
        let url = server.url("/v1/complete");
        async move { post(&url, &json!({"poses": [pose_json(&[3])]})).await }
    });
    tokio::time::sleep(Duration::from_millis(150)).await;
    let oip_good: Vec<(String, Value)> = OIP_INFER
        .iter()
        .map(|r| (concrete(r, &server), oip_request(&flat)))
        .collect();
    let all_good = || {
        good.iter()
            .map(|(r, b)| (r.to_string(), b.clone()))
            .chain(oip_good.iter().cloned())
    };
    for (route, body) in all_good() {
        let (status, v) = post(&server.url(&route), &body).await;
        assert_eq!(status, StatusCode::TOO_MANY_REQUESTS, "{route}: {v}");
    }
    server.begin_shutdown();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let readiness = ["/readyz", "/v2/health/ready"]
        .into_iter()
        .map(String::from)
        .chain(
            OIP_MODEL_GETS
                .iter()
                .filter(|r| r.ends_with("/ready"))
                .map(|r| concrete(r, &server)),
        );
    for route in readiness {
        let (status, _) = get(&server.url(&route)).await;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{route}");
    }
    for (route, body) in all_good() {
        let (status, v) = post(&server.url(&route), &body).await;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{route}: {v}");
    }
    let (status, v) = held.await.unwrap();
    assert_eq!(status, StatusCode::OK, "{v}");
    drop(server);

    // Authentication on, health and metrics included: every route answers 401 without a token.
    let token = "openapi-token-0123456789";
    let server = start(TestConfig {
        auth: sdr_gain::auth::Auth::new([token], true, true),
        ..TestConfig::default()
    })
    .await;
    for (method, route, _) in api().documented() {
        let url = server.url(&concrete(&route, &server));
        let status = if method == "GET" {
            get(&url).await.0
        } else {
            let body = good
                .iter()
                .find(|(r, _)| *r == route)
                .map_or(json!({}), |(_, b)| b.clone());
            post(&url, &body).await.0
        };
        // a route open to everyone (`security: [{}]`: the demo page) answers without one
        let open = api().doc()["paths"][&route][method.to_lowercase()]["security"] == json!([{}]);
        let want = if open {
            StatusCode::OK
        } else {
            StatusCode::UNAUTHORIZED
        };
        assert_eq!(status, want, "{method} {route}");
    }
    // ... and the admin route, with the token: a reload, a body that is not JSON, a refusal
    let url = server.url("/v1/admin/reload");
    for (body, want) in [
        (
            serde_json::to_vec(&json!({"model_dir": paper_model_dir()})).unwrap(),
            StatusCode::OK,
        ),
        (b"{".to_vec(), StatusCode::BAD_REQUEST),
        (
            serde_json::to_vec(&json!({"model_dir": "/nonexistent"})).unwrap(),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
    ] {
        let r = http_client()
            .post(&url)
            .bearer_auth(token)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        let (status, v) = answer("POST", &url, r).await;
        assert_eq!(status, want, "{}", String::from_utf8_lossy(&v));
    }
    server.stop().await.unwrap();

    let unchecked: Vec<_> = api()
        .documented()
        .difference(&api().checked())
        .filter(|(_, _, status)| status != "500")
        .cloned()
        .collect();
    assert!(
        unchecked.is_empty(),
        "documented answers never checked: {unchecked:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_capacity_is_refused_at_once_with_429() {
    // Capacity 1 pose, and the inference thread holds the first job for 600 ms.
    let server = start(holding(Duration::from_millis(600), 1)).await;
    let url = server.url("/v1/complete");
    let body = json!({"poses": [pose_json(&[3])]});
    let first = tokio::spawn({
        let url = url.clone();
        let body = body.clone();
        async move { post(&url, &body).await }
    });
    tokio::time::sleep(Duration::from_millis(150)).await;
    let preprocessed = preprocess_count(&server).await;
    let t = Instant::now();
    let (status, v) = post(&url, &body).await;
    assert_eq!(status, StatusCode::TOO_MANY_REQUESTS, "{v}");
    assert!(
        t.elapsed() < Duration::from_millis(300),
        "refused at once, not queued"
    );
    assert_eq!(error_of(&v).0, "overloaded");
    assert_eq!(
        preprocess_count(&server).await,
        preprocessed,
        "refused before its preprocessing"
    );
    // A pose with nothing missing needs no queue slot and is answered meanwhile.
    let (status, _) = post(&url, &json!({"poses": [pose_json(&[])]})).await;
    assert_eq!(status, StatusCode::OK);
    let (status, v) = first.await.unwrap();
    assert_eq!(
        status,
        StatusCode::OK,
        "the admitted request is answered: {v}"
    );
    let (status, _) = post(&url, &body).await;
    assert_eq!(status, StatusCode::OK, "capacity is released");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn callers_that_go_away_are_dropped_from_the_queue() {
    let server = start(holding(Duration::from_millis(500), 64)).await;
    let url = server.url("/v1/complete");
    let body = json!({"poses": [pose_json(&[3])]});
    let impatient = Client::builder()
        .no_proxy()
        .timeout(Duration::from_millis(100))
        .build()
        .unwrap();
    assert!(impatient.post(&url).json(&body).send().await.is_err());
    tokio::time::sleep(Duration::from_millis(700)).await;
    let text = http_client()
        .get(server.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(text.contains("sdr_gain_cancelled_jobs_total 1"), "{text}");
    assert!(text.contains("sdr_gain_queue_depth 0"), "{text}");
    let (status, _) = post(&url, &body).await;
    assert_eq!(status, StatusCode::OK);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_answers_admitted_work_and_refuses_new_work() {
    // Work is held 1 s in the batcher, so it is in flight when the signal comes.
    let mut server = start(holding(Duration::from_millis(1000), 64)).await;
    let url = server.url("/v1/complete");
    let body = json!({"poses": [pose_json(&[3])]});
    let in_flight: Vec<_> = (0..3)
        .map(|_| {
            let (url, body) = (url.clone(), body.clone());
            tokio::spawn(async move { post(&url, &body).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let signalled = Instant::now();
    server.begin_shutdown();
    tokio::time::sleep(Duration::from_millis(100)).await;

    // Draining: not ready, new work refused with 503, liveness still fine.
    let r = http_client()
        .get(server.url("/readyz"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
    let (status, v) = post(&url, &body).await;
    assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{v}");
    assert_eq!(error_of(&v).0, "shutting_down");

    for t in in_flight {
        let (status, v) = t.await.unwrap();
        assert_eq!(status, StatusCode::OK, "admitted work is answered: {v}");
    }
    let task = server.task.take().unwrap();
    tokio::time::timeout(Duration::from_secs(5), task)
        .await
        .expect("run returns within the drain timeout")
        .unwrap()
        .unwrap();
    assert!(signalled.elapsed() < Duration::from_secs(5));
    // And the port is closed.
    assert!(tokio::net::TcpStream::connect(server.http).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drain_timeout_bounds_shutdown() {
    let cfg = TestConfig {
        drain_timeout: Duration::from_millis(300),
        ..holding(Duration::from_secs(5), 64)
    };
    let mut server = start(cfg).await;
    let url = server.url("/v1/complete");
    let held = tokio::spawn(async move {
        let body = json!({"poses": [pose_json(&[3])]});
        http_client().post(&url).json(&body).send().await
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let t = Instant::now();
    server.begin_shutdown();
    let task = server.task.take().unwrap();
    tokio::time::timeout(Duration::from_secs(3), task)
        .await
        .expect("exit within the drain timeout")
        .unwrap()
        .unwrap();
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    held.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keep_alive_connection_serves_many_requests() {
    let server = start(TestConfig::default()).await;
    let mut tcp = tokio::net::TcpStream::connect(server.http).await.unwrap();
    let body = serde_json::to_string(&json!({"poses": [pose_json(&[4])]})).unwrap();
    for _ in 0..3 {
        let req = format!(
            "POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{body}",
            body.len()
        );
        tcp.write_all(req.as_bytes()).await.unwrap();
        let text = read_response(&mut tcp).await;
        assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    }
    server.stop().await.unwrap();
}

/// Reads one HTTP/1.1 response (headers and a content-length body) from a raw connection.
async fn read_response(tcp: &mut tokio::net::TcpStream) -> String {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        let n = tcp.read(&mut chunk).await.unwrap();
        assert!(n > 0, "connection closed early");
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf).to_string();
        if let Some(end) = text.find("\r\n\r\n") {
            let len = text[..end]
                .lines()
                .find_map(|l| {
                    l.to_ascii_lowercase()
                        .strip_prefix("content-length:")
                        .map(|v| v.trim().parse::<usize>().unwrap())
                })
                .unwrap_or(0);
            if buf.len() >= end + 4 + len {
                return text;
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_can_have_their_own_port() {
    let server = start(TestConfig {
        metrics_port: true,
        ..TestConfig::default()
    })
    .await;
    let addr = server.metrics.expect("metrics port");
    let r = http_client()
        .get(format!("http://{addr}/metrics"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r.text().await.unwrap().contains("sdr_gain_build_info"));
    let r = http_client()
        .post(format!("http://{addr}/v1/complete"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::NOT_FOUND, "only /metrics there");
    server.stop().await.unwrap();
}

/// One series of the server's metrics, scraped now.
async fn series_now(server: &common::TestServer, series: &str) -> f64 {
    common::metric_of(&common::scrape(server.http).await, series)
}

async fn preprocess_count(server: &common::TestServer) -> f64 {
    series_now(
        server,
        "sdr_gain_stage_duration_seconds_count{stage=\"preprocess\"}",
    )
    .await
}

async fn inline_jobs(server: &common::TestServer) -> f64 {
    series_now(server, "sdr_gain_inline_jobs_total").await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn small_requests_on_an_idle_server_run_inline_and_agree_with_batched_ones() {
    let server = start(TestConfig::default()).await;
    let url = server.url("/v1/complete");
    let alone = json!({"poses": [pose_json(&[4, 17])]});
    let (status, one) = post(&url, &alone).await;
    assert_eq!(status, StatusCode::OK, "{one}");
    assert_eq!(inline_jobs(&server).await, 1.0);

    // 40 poses exceed the inline limit (32): queued and batched, with the same answer.
    let many = json!({"poses": vec![pose_json(&[4, 17]); 40]});
    let (status, batched) = post(&url, &many).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(inline_jobs(&server).await, 1.0);
    for p in batched["poses"].as_array().unwrap() {
        for (a, b) in p["keypoints"]
            .as_array()
            .unwrap()
            .iter()
            .zip(one["poses"][0]["keypoints"].as_array().unwrap())
        {
            for k in 0..2 {
                let (a, b) = (a[k].as_f64().unwrap(), b[k].as_f64().unwrap());
                assert!((a - b).abs() < 1e-3, "batched {a} vs inline {b}");
            }
        }
    }
    server.stop().await.unwrap();

    // Inline disabled: everything is queued.
    let mut config = TestConfig::default();
    config.batcher.inline_max_poses = 0;
    let server = start(config).await;
    let (status, _) = post(&server.url("/v1/complete"), &alone).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(inline_jobs(&server).await, 0.0);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_keeper_runs_an_idle_model_and_changes_no_answer_nor_request_metric() {
    let alone = json!({"poses": [pose_json(&[4, 17])]});
    // off by default
    let server = start(TestConfig::default()).await;
    let (status, cold) = post(&server.url("/v1/complete"), &alone).await;
    assert_eq!(status, StatusCode::OK, "{cold}");
    tokio::time::sleep(Duration::from_millis(20)).await;
    assert_eq!(
        series_now(&server, "sdr_gain_keep_warm_runs_total").await,
        0.0
    );
    server.stop().await.unwrap();

    let mut config = TestConfig::default();
    config.batcher.keep_warm = Duration::from_millis(1);
    let server = start(config).await;
    let (_, models) = get(&server.url("/v1/models")).await;
    let models: Value = serde_json::from_slice(&models).unwrap();
    assert_eq!(
        models["models"][0]["batching"]["keep_warm_us"], 1000,
        "{models}"
    );
    // an idle server: the keeper runs about every millisecond
    common::metrics_until(
        server.http,
        Duration::from_secs(10),
        "three keep-warm runs",
        |m| common::metric(m, "sdr_gain_keep_warm_runs_total").is_some_and(|n| n >= 3.0),
    )
    .await;
    let (status, warm) = post(&server.url("/v1/complete"), &alone).await;
    assert_eq!(status, StatusCode::OK, "{warm}");
    // the same answer, bit for bit, as a server without a keeper
    assert_eq!(warm["poses"], cold["poses"]);
    // its runs are not requests: the stage and batch metrics saw the one request only
    let text = common::scrape(server.http).await;
    for series in [
        "sdr_gain_stage_duration_seconds_count{stage=\"inference\"}",
        "sdr_gain_batch_size_poses_count{part=\"pose\"}",
        "sdr_gain_inline_jobs_total",
    ] {
        assert_eq!(common::metric_of(&text, series), 1.0, "{series}");
    }
    server.stop().await.unwrap();

    // without inline runs there is nothing for it to keep warm: refused at start-up
    let mut config = sdr_gain::CoreConfig::default();
    config.batcher.keep_warm = Duration::from_millis(1);
    config.batcher.inline_max_poses = 0;
    let refused = sdr_gain::Core::new(
        common::load_model_from(common::model_dir()),
        config,
        sdr_gain::Metrics::new(),
    )
    .expect_err("--keep-warm-us without inline runs");
    assert!(refused.to_string().contains("--keep-warm-us"), "{refused}");
}
