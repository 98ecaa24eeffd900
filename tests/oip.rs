//! The Open Inference Protocol (KServe v2) on the real server (in-process, port 0, the
//! shipped model): REST via reqwest and gRPC via the generated client. Health, metadata,
//! inference equal to `/v1/complete`'s for the same poses (observed keypoints unchanged),
//! JSON and binary tensors, and the errors: their codes and messages naming the field.

mod common;

use common::{PERSON18, TestConfig, http_client, metric, scrape, start};
use reqwest::StatusCode;
use sdr_gain::grpc::oip::pb::{
    self,
    grpc_inference_service_client::GrpcInferenceServiceClient,
    model_infer_request::{InferInputTensor, InferRequestedOutputTensor},
};
use serde_json::{Value, json};
use tonic::Code;

/// PERSON18 in FP32 (the tensors' precision), `missing` keypoints as OpenPose sends them
/// (0, 0, 0).
fn pose32(missing: &[usize]) -> Vec<[f32; 3]> {
    PERSON18
        .iter()
        .enumerate()
        .map(|(i, k)| {
            if missing.contains(&i) {
                [0.0; 3]
            } else {
                k.map(|v| v as f32)
            }
        })
        .collect()
}

/// Two poses: one missing an elbow, one missing a wrist and an ankle.
fn poses() -> Vec<Vec<[f32; 3]>> {
    vec![pose32(&[3]), pose32(&[4, 13])]
}

fn flat(poses: &[Vec<[f32; 3]>]) -> Vec<f32> {
    poses.iter().flatten().flatten().copied().collect()
}

/// The same poses as `/v1/complete` JSON (the FP32 values, exactly).
fn v1_request(poses: &[Vec<[f32; 3]>]) -> Value {
    let poses: Vec<Value> = poses
        .iter()
        .map(|p| {
            let kps: Vec<[f64; 3]> = p.iter().map(|k| k.map(f64::from)).collect();
            json!({ "keypoints": kps })
        })
        .collect();
    json!({"layout": "openpose18", "poses": poses})
}

fn infer_body(poses: &[Vec<[f32; 3]>]) -> Value {
    json!({
        "id": "frame-1",
        "parameters": {"layout": "openpose18", "min_confidence": 0.0},
        "inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [poses.len(), 18, 3],
                    "data": poses}],
    })
}

async fn get(url: &str) -> (StatusCode, Value) {
    let r = http_client().get(url).send().await.unwrap();
    let status = r.status();
    (status, r.json().await.unwrap())
}

async fn post(url: &str, body: &Value) -> (StatusCode, Value) {
    let r = http_client().post(url).json(body).send().await.unwrap();
    let status = r.status();
    (status, r.json().await.unwrap())
}

/// The outputs of a JSON answer by name.
fn output<'a>(answer: &'a Value, name: &str) -> &'a Value {
    answer["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == name)
        .unwrap_or_else(|| panic!("no output {name} in {answer}"))
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// What `/v1/complete` answers for `poses`, as the OIP outputs would carry it: keypoints,
/// imputed flags, part statuses and the two radii (0 where not imputed), flat.
struct Expected {
    keypoints: Vec<f32>,
    imputed: Vec<bool>,
    status: Vec<String>,
    radius: [Vec<f32>; 2],
}

fn expected(v1: &Value) -> Expected {
    let mut e = Expected {
        keypoints: vec![],
        imputed: vec![],
        status: vec![],
        radius: [vec![], vec![]],
    };
    for pose in v1["poses"].as_array().unwrap() {
        for k in pose["keypoints"].as_array().unwrap() {
            e.keypoints.extend(f32s(k));
        }
        e.imputed.extend(
            pose["imputed"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_bool().unwrap()),
        );
        for (_, part) in pose["parts"].as_object().unwrap() {
            e.status.push(part["status"].as_str().unwrap().to_string());
        }
        for r in pose["radius"].as_array().unwrap() {
            for (l, out) in e.radius.iter_mut().enumerate() {
                out.push(r.as_array().map_or(0.0, |r| r[l].as_f64().unwrap() as f32));
            }
        }
    }
    e
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_health_metadata_and_readiness() {
    let server = start(TestConfig::default()).await;
    let (name, version) = {
        let info = server.core.info();
        (info.name.clone(), info.version.clone())
    };
    assert_eq!(
        get(&server.url("/v2/health/live")).await,
        (StatusCode::OK, json!({"live": true}))
    );
    assert_eq!(
        get(&server.url("/v2/health/ready")).await,
        (StatusCode::OK, json!({"ready": true}))
    );
    let (status, meta) = get(&server.url("/v2")).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(meta["name"], "sdr-gain");
    assert_eq!(meta["extensions"], json!(["binary_tensor_data"]));
    for route in [
        format!("/v2/models/{name}"),
        format!("/v2/models/{name}/versions/{version}"),
    ] {
        let (status, m) = get(&server.url(&route)).await;
        assert_eq!(status, StatusCode::OK, "{route}: {m}");
        assert_eq!(m["name"], name.as_str());
        assert_eq!(m["versions"], json!([version]));
        assert_eq!(
            m["inputs"],
            json!([{"name": "KEYPOINTS", "datatype": "FP32", "shape": [-1, -1, 3]},
                   {"name": "BBOX", "datatype": "FP32", "shape": [-1, 4]}])
        );
        let outputs: Vec<&str> = m["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o["name"].as_str().unwrap())
            .collect();
        assert_eq!(
            outputs,
            [
                "KEYPOINTS",
                "IMPUTED",
                "PART_STATUS",
                "RADIUS_50",
                "RADIUS_90"
            ]
        );
        assert_eq!(m["properties"]["parts"], "pose");
        assert_eq!(m["properties"]["radius_levels"], "0.5,0.9");
        assert_eq!(m["properties"]["optional_inputs"], "BBOX");
        assert_eq!(m["properties"]["uses_bbox"], "true");
        let (status, r) = get(&server.url(&format!("{route}/ready"))).await;
        assert_eq!(
            (status, r),
            (StatusCode::OK, json!({"name": name, "ready": true}))
        );
    }
    for route in [
        "/v2/models/nope".to_string(),
        "/v2/models/nope/ready".to_string(),
        format!("/v2/models/{name}/versions/9.9.9"),
        format!("/v2/models/{name}/versions/9.9.9/ready"),
    ] {
        let (status, e) = get(&server.url(&route)).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{route}: {e}");
        let message = e["error"].as_str().unwrap();
        assert!(message.contains(&name), "{route}: {message}");
    }
    // an unknown route under /v2 answers in the protocol's error shape too
    let (status, e) = get(&server.url("/v2/nothing")).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert!(e["error"].is_string(), "{e}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_infer_answers_as_v1_complete() {
    let server = start(TestConfig::default()).await;
    let (name, version) = {
        let info = server.core.info();
        (info.name.clone(), info.version.clone())
    };
    let poses = poses();
    let (status, v1) = post(&server.url("/v1/complete"), &v1_request(&poses)).await;
    assert_eq!(status, StatusCode::OK, "{v1}");
    let want = expected(&v1);
    assert!(want.imputed.iter().any(|&b| b), "something is imputed");

    for route in [
        format!("/v2/models/{name}/infer"),
        format!("/v2/models/{name}/versions/{version}/infer"),
    ] {
        let (status, answer) = post(&server.url(&route), &infer_body(&poses)).await;
        assert_eq!(status, StatusCode::OK, "{answer}");
        assert_eq!(answer["model_name"], name.as_str());
        assert_eq!(answer["model_version"], version.as_str());
        assert_eq!(answer["id"], "frame-1");
        let kp = output(&answer, "KEYPOINTS");
        assert_eq!(kp["datatype"], "FP32");
        assert_eq!(kp["shape"], json!([2, 18, 3]));
        let keypoints = f32s(&kp["data"]);
        assert_eq!(keypoints, want.keypoints);
        // observed keypoints exactly as sent
        let sent = flat(&poses);
        for (i, imputed) in want.imputed.iter().enumerate() {
            if !imputed {
                assert_eq!(keypoints[i * 3..i * 3 + 3], sent[i * 3..i * 3 + 3], "{i}");
            }
        }
        let imputed = output(&answer, "IMPUTED");
        assert_eq!(imputed["datatype"], "BOOL");
        assert_eq!(imputed["shape"], json!([2, 18]));
        assert_eq!(imputed["data"], json!(want.imputed));
        let status = output(&answer, "PART_STATUS");
        assert_eq!(status["datatype"], "BYTES");
        assert_eq!(status["shape"], json!([2, 1]));
        assert_eq!(status["data"], json!(want.status));
        assert_eq!(f32s(&output(&answer, "RADIUS_50")["data"]), want.radius[0]);
        assert_eq!(f32s(&output(&answer, "RADIUS_90")["data"]), want.radius[1]);
    }

    // flat data, requested outputs in the order asked, one of them binary
    let mut body = infer_body(&poses);
    body["inputs"][0]["data"] = json!(flat(&poses));
    body["outputs"] =
        json!([{"name": "IMPUTED"}, {"name": "KEYPOINTS", "parameters": {"binary_data": true}}]);
    let url = server.url(&format!("/v2/models/{name}/infer"));
    let r = http_client().post(&url).json(&body).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let json_length: usize = r.headers()["inference-header-content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let bytes = r.bytes().await.unwrap();
    let head: Value = serde_json::from_slice(&bytes[..json_length]).unwrap();
    let names: Vec<&str> = head["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["IMPUTED", "KEYPOINTS"]);
    assert_eq!(head["outputs"][0]["data"], json!(want.imputed));
    assert_eq!(
        head["outputs"][1]["parameters"]["binary_data_size"],
        2 * 18 * 3 * 4
    );
    let raw: Vec<f32> = bytes[json_length..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(raw, want.keypoints);

    // binary input (the extension's request side), every output binary
    let mut head = infer_body(&poses);
    let input = &mut head["inputs"][0];
    input.as_object_mut().unwrap().remove("data");
    input["parameters"] = json!({"binary_data_size": 2 * 18 * 3 * 4});
    head["parameters"]["binary_data_output"] = json!(true);
    let mut body = serde_json::to_vec(&head).unwrap();
    let json_length = body.len();
    body.extend(flat(&poses).iter().flat_map(|v| v.to_le_bytes()));
    let r = http_client()
        .post(&url)
        .header("inference-header-content-length", json_length)
        .header("content-type", "application/octet-stream")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()["content-type"], "application/octet-stream");
    let n: usize = r.headers()["inference-header-content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let bytes = r.bytes().await.unwrap();
    let head: Value = serde_json::from_slice(&bytes[..n]).unwrap();
    let sizes: Vec<u64> = head["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["parameters"]["binary_data_size"].as_u64().unwrap())
        .collect();
    assert_eq!(sizes.iter().sum::<u64>() as usize, bytes.len() - n);
    let raw: Vec<f32> = bytes[n..n + sizes[0] as usize]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(raw, want.keypoints);

    // coco17 with a threshold, as /v1/complete with the same settings
    let coco: Vec<[f32; 3]> = (0..17)
        .map(|i| {
            if i == 9 {
                [5.0, 5.0, 0.05]
            } else {
                [100.0 + 3.0 * i as f32, 200.0 + 10.0 * i as f32, 0.9]
            }
        })
        .collect();
    let mut v1 = v1_request(std::slice::from_ref(&coco));
    v1["layout"] = json!("coco17");
    v1["min_confidence"] = json!(0.1);
    let (_, v1) = post(&server.url("/v1/complete"), &v1).await;
    let (status, answer) = post(
        &url,
        &json!({"parameters": {"layout": "coco17", "min_confidence": 0.1},
                "inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [1, 17, 3],
                            "data": coco}]}),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{answer}");
    let want = expected(&v1);
    assert_eq!(f32s(&output(&answer, "KEYPOINTS")["data"]), want.keypoints);
    assert_eq!(output(&answer, "IMPUTED")["data"], json!(want.imputed));
    assert_eq!(output(&answer, "IMPUTED")["shape"], json!([1, 17]));

    let text = scrape(server.http).await;
    assert_eq!(
        requests(&text, "ok", "/v2/models/{name}/infer", "http"),
        Some(4.0),
        "{text}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_errors_name_the_field() {
    let server = start(TestConfig::default()).await;
    let name = server.core.info().name.clone();
    let url = server.url(&format!("/v2/models/{name}/infer"));
    let good = infer_body(&poses());
    let with = |path: &[&str], value: Value| {
        let mut b = good.clone();
        let mut at = &mut b;
        for p in path {
            at = match p.parse::<usize>() {
                Ok(i) => &mut at[i],
                Err(_) => &mut at[*p],
            };
        }
        *at = value;
        b
    };
    let mut out_of_range = poses();
    out_of_range[1][2][0] = -5.0;
    for (body, want, starts) in [
        (
            with(&["inputs", "0", "shape"], json!([2, 17, 3])),
            StatusCode::BAD_REQUEST,
            "inputs[0].shape: KEYPOINTS must be [N, 18, 3]",
        ),
        (
            with(&["inputs", "0", "datatype"], json!("FP64")),
            StatusCode::BAD_REQUEST,
            "inputs[0].datatype: KEYPOINTS must be FP32, got FP64",
        ),
        (
            with(&["inputs"], json!([])),
            StatusCode::BAD_REQUEST,
            "inputs: needs the input KEYPOINTS",
        ),
        (
            with(&["inputs", "0", "name"], json!("POSES")),
            StatusCode::BAD_REQUEST,
            "inputs[0].name: unknown input \"POSES\"",
        ),
        (
            with(&["inputs", "0", "data"], json!([1, 2, 3])),
            StatusCode::BAD_REQUEST,
            "inputs[0].data: KEYPOINTS of shape [2, 18, 3] needs 108 values, got 3",
        ),
        (
            with(&["outputs"], json!([{"name": "NOPE"}])),
            StatusCode::BAD_REQUEST,
            "outputs[0].name: unknown output \"NOPE\"",
        ),
        (
            with(
                &["outputs"],
                json!([{"name": "IMPUTED"}, {"name": "KEYPOINTS"}, {"name": "IMPUTED"}]),
            ),
            StatusCode::BAD_REQUEST,
            "outputs[2].name: \"IMPUTED\" requested more than once",
        ),
        (
            with(&["parameters", "layout"], json!("coco18")),
            StatusCode::BAD_REQUEST,
            "parameters.layout: unknown layout",
        ),
        (
            with(&["parameters", "min_confidence"], json!(-1)),
            StatusCode::BAD_REQUEST,
            "parameters.min_confidence: must be a finite number in [0, 1e6]",
        ),
        (
            with(&["inputs", "0", "data"], json!(out_of_range)),
            StatusCode::BAD_REQUEST,
            "KEYPOINTS[1][2][0]: x must be in [0, 1e6] pixels",
        ),
        (
            with(&["inputs", "0", "shape"], json!([0, 18, 3])),
            StatusCode::BAD_REQUEST,
            "inputs[0].data",
        ),
    ] {
        let (status, e) = post(&url, &body).await;
        assert_eq!(status, want, "{e}");
        let message = e["error"].as_str().unwrap_or_else(|| panic!("{e}"));
        assert!(
            message.starts_with(starts),
            "{message} should start with {starts}"
        );
    }
    // too many poses: the core's limit (64 in the tests), in the protocol's terms
    let many = vec![pose32(&[3]); 65];
    let (status, e) = post(&url, &infer_body(&many)).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(
        e["error"]
            .as_str()
            .unwrap()
            .starts_with("KEYPOINTS: at most 64 poses per request, got 65"),
        "{e}"
    );
    // not JSON, an unknown model, a version, a body over the limit
    let r = http_client().post(&url).body("{").send().await.unwrap();
    assert_eq!(r.status(), StatusCode::BAD_REQUEST);
    let (status, e) = post(&server.url("/v2/models/nope/infer"), &good).await;
    assert_eq!(status, StatusCode::NOT_FOUND, "{e}");
    assert!(
        e["error"]
            .as_str()
            .unwrap()
            .contains("unknown model \"nope\"")
    );
    let (status, _) = post(
        &server.url(&format!("/v2/models/{name}/versions/0/infer")),
        &good,
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let r = http_client()
        .post(&url)
        .body(vec![b' '; 300 * 1024])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let text = scrape(server.http).await;
    assert!(
        requests(&text, "invalid", "/v2/models/{name}/infer", "http").unwrap_or(0.0) >= 13.0,
        "{text}"
    );
    server.stop().await.unwrap();
}

fn grpc_input(poses: &[Vec<[f32; 3]>], typed: bool) -> (InferInputTensor, Vec<Vec<u8>>) {
    let values = flat(poses);
    let tensor = InferInputTensor {
        name: "KEYPOINTS".into(),
        datatype: "FP32".into(),
        shape: vec![poses.len() as i64, 18, 3],
        parameters: Default::default(),
        contents: typed.then(|| pb::InferTensorContents {
            fp32_contents: values.clone(),
            ..Default::default()
        }),
    };
    let raw = if typed {
        vec![]
    } else {
        vec![values.iter().flat_map(|v| v.to_le_bytes()).collect()]
    };
    (tensor, raw)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_inference_service() {
    let server = start(TestConfig::default()).await;
    let (name, version) = {
        let info = server.core.info();
        (info.name.clone(), info.version.clone())
    };
    let mut c = GrpcInferenceServiceClient::new(common::channel(server.grpc).await);
    assert!(
        c.server_live(pb::ServerLiveRequest {})
            .await
            .unwrap()
            .into_inner()
            .live
    );
    assert!(
        c.server_ready(pb::ServerReadyRequest {})
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    let meta = c
        .server_metadata(pb::ServerMetadataRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(meta.name, "sdr-gain");
    let m = c
        .model_metadata(pb::ModelMetadataRequest {
            name: name.clone(),
            version: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(m.versions, vec![version.clone()]);
    assert_eq!(m.inputs[0].name, "KEYPOINTS");
    assert_eq!(
        (m.inputs[1].name.as_str(), &m.inputs[1].shape[..]),
        ("BBOX", &[-1, 4][..])
    );
    assert_eq!(m.properties["optional_inputs"], "BBOX");
    assert_eq!(m.outputs.len(), 5);
    assert_eq!(m.properties["parts"], "pose");
    assert!(
        c.model_ready(pb::ModelReadyRequest {
            name: name.clone(),
            version: version.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .ready
    );
    for (n, v) in [("nope", ""), (name.as_str(), "9")] {
        let e = c
            .model_ready(pb::ModelReadyRequest {
                name: n.into(),
                version: v.into(),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{e:?}");
    }

    let poses = poses();
    let (_, v1) = post(&server.url("/v1/complete"), &v1_request(&poses)).await;
    let want = expected(&v1);
    for typed in [false, true] {
        let (input, raw) = grpc_input(&poses, typed);
        let r = c
            .model_infer(pb::ModelInferRequest {
                model_name: name.clone(),
                model_version: String::new(),
                id: "7".into(),
                parameters: [(
                    "layout".to_string(),
                    pb::InferParameter {
                        parameter_choice: Some(pb::infer_parameter::ParameterChoice::StringParam(
                            "openpose18".into(),
                        )),
                    },
                )]
                .into(),
                inputs: vec![input],
                outputs: vec![],
                raw_input_contents: raw,
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((r.model_name.as_str(), r.id.as_str()), (name.as_str(), "7"));
        let names: Vec<&str> = r.outputs.iter().map(|o| o.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "KEYPOINTS",
                "IMPUTED",
                "PART_STATUS",
                "RADIUS_50",
                "RADIUS_90"
            ]
        );
        assert_eq!(r.raw_output_contents.len(), 5);
        let f32s = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect()
        };
        assert_eq!(r.outputs[0].shape, vec![2, 18, 3]);
        assert_eq!(f32s(&r.raw_output_contents[0]), want.keypoints);
        let imputed: Vec<bool> = r.raw_output_contents[1].iter().map(|&b| b == 1).collect();
        assert_eq!(imputed, want.imputed);
        let mut status = vec![];
        let mut b = &r.raw_output_contents[2][..];
        while !b.is_empty() {
            let n = u32::from_le_bytes(b[..4].try_into().unwrap()) as usize;
            status.push(String::from_utf8(b[4..4 + n].to_vec()).unwrap());
            b = &b[4 + n..];
        }
        assert_eq!(status, want.status);
        assert_eq!(f32s(&r.raw_output_contents[3]), want.radius[0]);
        assert_eq!(f32s(&r.raw_output_contents[4]), want.radius[1]);
    }

    // requested outputs only
    let (input, raw) = grpc_input(&poses, false);
    let r = c
        .model_infer(pb::ModelInferRequest {
            model_name: name.clone(),
            inputs: vec![input.clone()],
            outputs: vec![InferRequestedOutputTensor {
                name: "IMPUTED".into(),
                parameters: Default::default(),
            }],
            raw_input_contents: raw.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.outputs.len(), 1);
    assert_eq!(r.outputs[0].datatype, "BOOL");

    // errors: the code and a message naming the field
    let base = pb::ModelInferRequest {
        model_name: name.clone(),
        inputs: vec![input.clone()],
        raw_input_contents: raw.clone(),
        ..Default::default()
    };
    let mut bad_shape = base.clone();
    bad_shape.inputs[0].shape = vec![2, 18];
    let mut bad_type = base.clone();
    bad_type.inputs[0].datatype = "INT32".into();
    let mut short_raw = base.clone();
    short_raw.raw_input_contents[0].truncate(10);
    let mut no_input = base.clone();
    no_input.inputs.clear();
    no_input.raw_input_contents.clear();
    let mut unknown_model = base.clone();
    unknown_model.model_name = "nope".into();
    let mut unknown_version = base.clone();
    unknown_version.model_version = "0.0.1".into();
    for (req, code, starts) in [
        (
            bad_shape,
            Code::InvalidArgument,
            "inputs[0].shape: KEYPOINTS must be",
        ),
        (
            bad_type,
            Code::InvalidArgument,
            "inputs[0].datatype: KEYPOINTS must be FP32",
        ),
        (
            short_raw,
            Code::InvalidArgument,
            "raw_input_contents[0]: KEYPOINTS of shape",
        ),
        (
            no_input,
            Code::InvalidArgument,
            "inputs: needs the input KEYPOINTS",
        ),
        (unknown_model, Code::NotFound, "unknown model \"nope\""),
        (unknown_version, Code::NotFound, "model "),
    ] {
        let e = c.model_infer(req).await.unwrap_err();
        assert_eq!(e.code(), code, "{e:?}");
        assert!(
            e.message().starts_with(starts),
            "{} should start with {starts}",
            e.message()
        );
    }

    let text = scrape(server.http).await;
    let infer = "inference.GRPCInferenceService/ModelInfer";
    assert_eq!(requests(&text, "ok", infer, "grpc"), Some(3.0), "{text}");
    assert_eq!(
        requests(&text, "invalid", infer, "grpc"),
        Some(6.0),
        "{text}"
    );
    server.stop().await.unwrap();
}

/// Authentication applies as to the service's own routes (the health routes and methods
/// open by default), and every answer carries the request id.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn authentication_and_request_ids() {
    let token = "oip-test-token-0123456789";
    let server = start(TestConfig {
        auth: sdr_gain::auth::Auth::new([token], false, false),
        ..TestConfig::default()
    })
    .await;
    let name = server.core.info().name.clone();
    let url = server.url(&format!("/v2/models/{name}/infer"));
    let r = http_client()
        .post(&url)
        .json(&infer_body(&poses()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let e: Value = r.json().await.unwrap();
    assert!(
        e["error"].as_str().unwrap().starts_with("unauthenticated"),
        "{e}"
    );
    let r = http_client()
        .post(&url)
        .bearer_auth(token)
        .header("x-request-id", "oip-42")
        .json(&infer_body(&poses()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()["x-request-id"], "oip-42");
    let (status, _) = get(&server.url("/v2/health/ready")).await;
    assert_eq!(status, StatusCode::OK, "health is open");
    let (status, _) = get(&server.url("/v2")).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);

    let mut c = GrpcInferenceServiceClient::new(common::channel(server.grpc).await);
    assert!(
        c.server_live(pb::ServerLiveRequest {})
            .await
            .unwrap()
            .into_inner()
            .live
    );
    let (input, raw) = grpc_input(&poses(), false);
    let req = pb::ModelInferRequest {
        model_name: name.clone(),
        inputs: vec![input],
        raw_input_contents: raw,
        ..Default::default()
    };
    let e = c.model_infer(req.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    let mut authed = tonic::Request::new(req);
    authed
        .metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    authed
        .metadata_mut()
        .insert("x-request-id", "oip-43".parse().unwrap());
    let r = c.model_infer(authed).await.unwrap();
    assert_eq!(r.metadata().get("x-request-id").unwrap(), "oip-43");
    let text = scrape(server.http).await;
    assert_eq!(
        requests(
            &text,
            "unauthenticated",
            "inference.GRPCInferenceService/ModelInfer",
            "grpc"
        ),
        Some(1.0),
        "{text}"
    );
    server.stop().await.unwrap();
}

/// A `ModelInfer` message tonic refuses before the handler (not protobuf, over the size
/// limit) is INVALID_ARGUMENT / OUT_OF_RANGE, never INTERNAL, and counted as invalid on
/// its route, as for `Complete`; so is one of another method.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_messages_are_the_callers_fault() {
    let server = start(TestConfig::default()).await;
    let method = "inference.GRPCInferenceService/ModelInfer";
    for (what, body, code) in [
        ("not protobuf", common::raw_grpc::frame(&[0xff; 16]), 3),
        (
            "over the limit",
            common::raw_grpc::frame(&vec![0u8; 300 * 1024]),
            11,
        ),
    ] {
        let a = common::raw_grpc::call(server.grpc, method, &[], body).await;
        assert_eq!(a.status, code, "{what}: {a:?}");
    }
    let text = scrape(server.http).await;
    assert_eq!(
        requests(&text, "invalid", method, "grpc"),
        Some(2.0),
        "{text}"
    );
    // the same for the other methods (here ModelMetadata: field 1 with a wire type that
    // cannot carry a string)
    let method = "inference.GRPCInferenceService/ModelMetadata";
    let a = common::raw_grpc::call(
        server.grpc,
        method,
        &[],
        common::raw_grpc::frame(&[0x0d, 1]),
    )
    .await;
    assert_eq!(a.status, 3, "{a:?}");
    let text = scrape(server.http).await;
    assert_eq!(
        requests(&text, "invalid", method, "grpc"),
        Some(1.0),
        "{text}"
    );
    server.stop().await.unwrap();
}

/// `sdr_gain_requests_total` of one outcome, route and transport in the metrics `text`.
fn requests(text: &str, outcome: &str, route: &str, transport: &str) -> Option<f64> {
    metric(
        text,
        &format!(
            "sdr_gain_requests_total{{outcome=\"{outcome}\",route=\"{route}\",transport=\"{transport}\"}}"
        ),
    )
}

/// `BBOX` [N, 4] FP32 beside `KEYPOINTS`: one box per pose.
fn bbox_input(boxes: &[[f32; 4]]) -> Value {
    json!({"name": "BBOX", "datatype": "FP32", "shape": [boxes.len(), 4], "data": boxes})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bbox_tensor_is_accepted_and_checked() {
    let server = start(TestConfig::default()).await;
    let name = server.core.info().name.clone();
    let url = server.url(&format!("/v2/models/{name}/infer"));
    let boxes = [
        [105.0f32, 325.0, 200.0, 625.0],
        [100.0, 320.0, 210.0, 630.0],
    ];
    // the default model reads the box: the answer with BBOX differs from the one without,
    // and is the same whichever input comes first
    let plain = infer_body(&poses());
    let mut with_box = plain.clone();
    with_box["inputs"]
        .as_array_mut()
        .unwrap()
        .push(bbox_input(&boxes));
    let (status, without) = post(&url, &plain).await;
    assert_eq!(status, StatusCode::OK, "{without}");
    let (status, with) = post(&url, &with_box).await;
    assert_eq!(status, StatusCode::OK, "{with}");
    assert_ne!(with["outputs"], without["outputs"]);
    // BBOX first is as good
    with_box["inputs"].as_array_mut().unwrap().swap(0, 1);
    let (status, first) = post(&url, &with_box).await;
    assert_eq!(status, StatusCode::OK, "{first}");
    assert_eq!(first["outputs"], with["outputs"]);
    let with_boxes = |b: Value| {
        let mut body = plain.clone();
        body["inputs"].as_array_mut().unwrap().push(b);
        body
    };
    let mut fp64 = bbox_input(&boxes);
    fp64["datatype"] = json!("FP64");
    for (body, starts) in [
        (
            with_boxes(bbox_input(&boxes[..1])),
            "inputs[1].shape: BBOX must be [N, 4] (x_min, y_min, x_max, y_max per pose) with N = \
             KEYPOINTS' N (2), got [1, 4]",
        ),
        (
            with_boxes(json!({"name": "BBOX", "datatype": "FP32", "shape": [2, 5],
                              "data": vec![0.0; 10]})),
            "inputs[1].shape: BBOX must be [N, 4]",
        ),
        (
            with_boxes(json!({"name": "BBOX", "datatype": "FP32", "shape": [2, 4],
                              "data": [1.0, 2.0]})),
            "inputs[1].data: BBOX of shape [2, 4] needs 8 values, got 2",
        ),
        (
            with_boxes(fp64),
            "inputs[1].datatype: BBOX must be FP32, got FP64",
        ),
        (
            with_boxes(bbox_input(&[boxes[0], [100.0, 320.0, 90.0, 630.0]])),
            "BBOX[1]: x_max must be greater than x_min, got 100 and 90",
        ),
        (
            with_boxes(bbox_input(&[[-1.0, 325.0, 200.0, 625.0], boxes[1]])),
            "BBOX[0][0]: x_min must be in [0, 1e6] pixels, got -1",
        ),
        (
            {
                let mut b = with_boxes(bbox_input(&boxes));
                let again = b["inputs"][1].clone();
                b["inputs"].as_array_mut().unwrap().push(again);
                b
            },
            "inputs[2].name: BBOX given more than once",
        ),
    ] {
        let (status, e) = post(&url, &body).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{e}");
        let message = e["error"].as_str().unwrap_or_else(|| panic!("{e}"));
        assert!(
            message.starts_with(starts),
            "{message} should start with {starts}"
        );
    }
    // gRPC: BBOX as raw contents beside KEYPOINTS', and its size checked
    let mut c = GrpcInferenceServiceClient::new(common::channel(server.grpc).await);
    let (keypoints, mut raw) = grpc_input(&poses(), false);
    raw.push(
        boxes
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    );
    let bbox = InferInputTensor {
        name: "BBOX".into(),
        datatype: "FP32".into(),
        shape: vec![2, 4],
        parameters: Default::default(),
        contents: None,
    };
    let req = pb::ModelInferRequest {
        model_name: name.clone(),
        inputs: vec![keypoints, bbox],
        raw_input_contents: raw,
        ..Default::default()
    };
    let r = c.model_infer(req.clone()).await.unwrap().into_inner();
    assert_eq!(r.outputs[0].name, "KEYPOINTS");
    let mut short = req;
    short.raw_input_contents[1].truncate(12);
    let e = c.model_infer(short).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message()
            .starts_with("raw_input_contents[1]: BBOX of shape [2, 4] needs 32 bytes"),
        "{}",
        e.message()
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bbox_tensor_reaches_a_model_that_reads_it() {
    let dir = common::onnx::write_box_model("oip-box", &common::onnx::BoxModel::default());
    let server = start(TestConfig {
        model: dir.clone(),
        ..TestConfig::default()
    })
    .await;
    let (status, m) = get(&server.url("/v2/models/box-test")).await;
    assert_eq!(status, StatusCode::OK, "{m}");
    assert_eq!(m["properties"]["uses_bbox"], "true");
    // the legs missing; the box model puts them at the box's first corner
    let legs = [9, 10, 12, 13];
    let boxes = [[101.5f32, 322.25, 205.0, 630.0]];
    let mut body = infer_body(&[pose32(&legs)]);
    body["inputs"]
        .as_array_mut()
        .unwrap()
        .push(bbox_input(&boxes));
    let (status, answer) = post(&server.url("/v2/models/box-test/infer"), &body).await;
    assert_eq!(status, StatusCode::OK, "{answer}");
    let keypoints = f32s(&output(&answer, "KEYPOINTS")["data"]);
    for j in legs {
        let (x, y) = (keypoints[3 * j], keypoints[3 * j + 1]);
        assert!(
            (x - boxes[0][0]).abs() < 1e-2 && (y - boxes[0][1]).abs() < 1e-2,
            "keypoint {j} at ({x}, {y})"
        );
    }
    server.stop().await.unwrap();
    std::fs::remove_dir_all(dir).ok();
}
