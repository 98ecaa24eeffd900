//! The real server (in-process, port 0, real model) over real gRPC: unary, streaming,
//! errors, limits, health, reflection and shutdown (deadlines: tests/faults.rs).

mod common;

use std::time::{Duration, Instant};

use common::{
    PERSON18, TestConfig, channel, grpc_client, holding, metric, pb_pose, pb_request, raw_grpc,
    scrape, start,
};
use prost::Message;
use sdr_gain::grpc::pb::{
    BoundingBox, CompleteRequest, CompleteStreamRequest, CompleteStreamResponse, Keypoint, Layout,
    PartStatus, Pose, complete_stream_response::Result as FrameResult,
    pose_completion_client::PoseCompletionClient,
};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request};
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unary_complete() {
    let server = start(TestConfig::default()).await;
    let mut c = grpc_client(server.grpc).await;
    let mut req = Request::new(pb_request(vec![pb_pose(&[4, 10]), pb_pose(&[])]));
    req.metadata_mut()
        .insert("x-request-id", "grpc-test-1".parse().unwrap());
    let resp = c.complete(req).await.expect("ok").into_inner();
    assert_eq!(resp.model, server.core.info().id.as_ref());
    assert_eq!(resp.layout, Layout::Openpose18 as i32);
    assert_eq!(resp.poses.len(), 2);
    let p = &resp.poses[0];
    assert_eq!(p.keypoints.len(), 18);
    for (j, k) in p.keypoints.iter().enumerate() {
        if j == 4 || j == 10 {
            assert!(p.imputed[j]);
            assert_eq!(k.c, 0.0);
        } else {
            assert!(!p.imputed[j]);
            assert_eq!(
                [k.x, k.y, k.c],
                PERSON18[j],
                "observed keypoint {j} unchanged"
            );
        }
    }
    let statuses: Vec<(String, i32)> = p.parts.iter().map(|x| (x.name.clone(), x.status)).collect();
    assert_eq!(
        statuses,
        vec![("pose".to_string(), PartStatus::Imputed as i32)]
    );
    // radii: one entry per keypoint, two radii (50 %, 90 %) where imputed, none elsewhere
    assert_eq!(resp.radius_levels, vec![0.5, 0.9]);
    assert_eq!(p.radius.len(), 18);
    for (j, r) in p.radius.iter().enumerate() {
        if p.imputed[j] {
            assert_eq!(r.pixels.len(), 2, "keypoint {j}");
            assert!(
                0.0 < r.pixels[0] && r.pixels[0] < r.pixels[1],
                "keypoint {j}: {:?}",
                r.pixels
            );
        } else {
            assert!(r.pixels.is_empty(), "keypoint {j}");
        }
    }
    assert!(resp.poses[1].imputed.iter().all(|b| !b));
    assert!(resp.poses[1].radius.iter().all(|r| r.pixels.is_empty()));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_arguments_name_the_field() {
    let cfg = TestConfig {
        max_poses: 3,
        ..TestConfig::default()
    };
    let server = start(cfg).await;
    let mut c = grpc_client(server.grpc).await;
    let mut short = pb_pose(&[]);
    short.keypoints.pop();
    let mut nan = pb_pose(&[]);
    nan.keypoints[2].x = f64::NAN;
    let mut inf = pb_pose(&[]);
    inf.keypoints[2].y = f64::INFINITY;
    let mut negative = pb_pose(&[]);
    negative.keypoints[7].x = -1.0;
    let mut absurd = pb_pose(&[]);
    absurd.keypoints[6].y = 2.0e6;
    let cases = vec![
        (
            pb_request(vec![absurd]),
            "poses[0].keypoints[6][1]: y must be in [0, 1e6] pixels",
        ),
        (
            pb_request(vec![short]),
            "poses[0].keypoints: layout openpose18 needs exactly 18 keypoints, got 17",
        ),
        (
            pb_request(vec![nan]),
            "poses[0].keypoints[2][0]: x must be a finite number, got NaN",
        ),
        (
            pb_request(vec![inf]),
            "poses[0].keypoints[2][1]: y must be a finite number, got inf",
        ),
        (
            pb_request(vec![negative]),
            "poses[0].keypoints[7][0]: x must be in [0, 1e6] pixels",
        ),
        (pb_request(vec![]), "poses: must contain at least one pose"),
        (
            pb_request(vec![pb_pose(&[]); 4]),
            "poses: at most 3 poses per request, got 4",
        ),
        (
            CompleteRequest {
                layout: 7,
                ..pb_request(vec![pb_pose(&[])])
            },
            "layout: unknown layout value 7",
        ),
        (
            CompleteRequest {
                layout: Layout::Body25 as i32,
                ..pb_request(vec![pb_pose(&[])])
            },
            "layout body25 needs exactly 25 keypoints",
        ),
        (
            CompleteRequest {
                min_confidence: f64::NAN,
                ..pb_request(vec![pb_pose(&[])])
            },
            "min_confidence: must be a finite number",
        ),
    ];
    for (req, needle) in cases {
        let status = c.complete(req).await.expect_err("rejected");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(
            status.message().contains(needle),
            "{:?} should contain {needle:?}",
            status.message()
        );
    }
    // A message over the size limit is refused by tonic's decoder with OUT_OF_RANGE, naming
    // the size and the limit (documented in the proto).
    let cfg_limit = TestConfig::default().max_body_bytes;
    let huge = pb_request(vec![pb_pose(&[]); cfg_limit / 200]);
    let status = c.complete(huge).await.expect_err("too large");
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
    assert!(
        status.message().contains("too large") && status.message().contains("limit"),
        "{status:?}"
    );
    // Still serving.
    c.complete(pb_request(vec![pb_pose(&[3])]))
        .await
        .expect("ok");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bbox_is_converted_and_checked() {
    let server = start(TestConfig::default()).await;
    let mut c = grpc_client(server.grpc).await;
    let with = |bbox: [f64; 4]| {
        let mut p = pb_pose(&[4, 12]);
        let [x_min, y_min, x_max, y_max] = bbox;
        p.bbox = Some(BoundingBox {
            x_min,
            y_min,
            x_max,
            y_max,
        });
        p
    };
    // the default model reads the box: the same request through the core, with the box as
    // HTTP's `bbox`, gives the same answer; without the box the imputed keypoints differ
    let bbox = [105.0, 325.0, 200.0, 625.0];
    let resp = c
        .complete(pb_request(vec![with(bbox), pb_pose(&[4, 12])]))
        .await
        .expect("ok")
        .into_inner();
    let direct = sdr_gain::core::Pose {
        keypoints: common::person18_missing(&[4, 12]),
        bbox: Some(bbox),
    };
    let want = server
        .core
        .complete(&sdr_gain::CompleteRequest {
            layout: sdr_gain::layout::Layout::Openpose18,
            min_confidence: 0.0,
            poses: vec![direct],
        })
        .await
        .expect("core");
    for k in [4, 12] {
        let (got, want) = (
            &resp.poses[0].keypoints[k],
            want.poses[0].keypoints[k].unwrap(),
        );
        assert_eq!([got.x, got.y], [want[0], want[1]], "keypoint {k}");
        assert_ne!(resp.poses[0].keypoints[k], resp.poses[1].keypoints[k]);
    }
    assert_eq!(resp.poses[0].imputed, resp.poses[1].imputed);
    for (bbox, needle) in [
        (
            [200.0, 325.0, 105.0, 625.0],
            "poses[1].bbox: x_max must be greater than x_min, got 200 and 105",
        ),
        (
            [105.0, 325.0, 200.0, f64::NAN],
            "poses[1].bbox[3]: y_max must be a finite number, got NaN",
        ),
        (
            [105.0, -2.0, 200.0, 625.0],
            "poses[1].bbox[1]: y_min must be in [0, 1e6] pixels, got -2",
        ),
        // an unset box message is all zeros: no box of any extent
        (
            [0.0; 4],
            "poses[1].bbox: x_max must be greater than x_min, got 0 and 0",
        ),
    ] {
        let req = pb_request(vec![pb_pose(&[]), with(bbox)]);
        let status = c.complete(req.clone()).await.expect_err("rejected");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert_eq!(status.message(), needle);
        // the same rule per frame of a stream
        let mut answers = c
            .complete_stream(tokio_stream::iter([CompleteStreamRequest {
                frame_id: 7,
                request: Some(req),
            }]))
            .await
            .expect("stream")
            .into_inner();
        let a = answers
            .message()
            .await
            .expect("message")
            .expect("an answer");
        match a.result {
            Some(FrameResult::Error(e)) => {
                assert_eq!(e.code, Code::InvalidArgument as i32);
                assert_eq!(e.message, needle);
            }
            other => panic!("frame answered {other:?}"),
        }
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_answers_every_frame_in_order() {
    let server = start(TestConfig::default()).await;
    let mut c = grpc_client(server.grpc).await;
    let frames: Vec<CompleteStreamRequest> = (0..40u64)
        .map(|i| {
            let request = if i % 7 == 3 {
                // A bad frame: the answer carries the error and the stream goes on.
                let mut bad = pb_pose(&[]);
                bad.keypoints.truncate(5);
                Some(pb_request(vec![bad]))
            } else if i == 11 {
                None
            } else {
                Some(pb_request(vec![
                    pb_pose(&[(i % 18) as usize]);
                    1 + (i % 3) as usize
                ]))
            };
            CompleteStreamRequest {
                frame_id: 1000 + i,
                request,
            }
        })
        .collect();
    let mut answers = c
        .complete_stream(tokio_stream::iter(frames.clone()))
        .await
        .expect("stream")
        .into_inner();
    let mut got = Vec::new();
    while let Some(a) = answers.message().await.expect("message") {
        got.push(a);
    }
    assert_eq!(got.len(), frames.len(), "one answer per frame");
    for (a, f) in got.iter().zip(&frames) {
        assert_eq!(a.frame_id, f.frame_id, "in order");
        let i = f.frame_id - 1000;
        match a.result.as_ref().expect("result") {
            FrameResult::Response(r) => {
                assert!(i % 7 != 3 && i != 11, "frame {i} should have failed");
                assert_eq!(r.poses.len(), 1 + (i % 3) as usize);
                let j = (i % 18) as usize;
                assert!(r.poses[0].imputed[j], "frame {i}: keypoint {j} imputed");
            }
            FrameResult::Error(e) => {
                assert!(i % 7 == 3 || i == 11, "frame {i} failed: {e:?}");
                assert_eq!(e.code, Code::InvalidArgument as i32);
                assert_eq!(e.reason, "invalid_argument");
                assert!(
                    e.message.starts_with("poses[0].keypoints") || e.message.starts_with("request"),
                    "{}",
                    e.message
                );
            }
        }
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection() {
    let mut server = start(holding(Duration::from_millis(800), 64)).await;
    let channel = channel(server.grpc).await;
    let mut health = HealthClient::new(channel.clone());
    for service in ["", sdr_gain::grpc::SERVICE_NAME] {
        let r = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, 1, "{service:?} SERVING");
    }

    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
    };
    let mut reflection = ServerReflectionClient::new(channel.clone());
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = reflection
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = resp.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected {msg:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"sdrgain.v1.PoseCompletion".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );

    // While draining (work held in flight), health turns NOT_SERVING.
    let mut c = PoseCompletionClient::new(channel.clone());
    let held = tokio::spawn(async move { c.complete(pb_request(vec![pb_pose(&[3])])).await });
    tokio::time::sleep(Duration::from_millis(150)).await;
    server.begin_shutdown();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let r = health
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.status, 2, "NOT_SERVING while draining");
    let mut c2 = PoseCompletionClient::new(channel);
    let refused = c2
        .complete(pb_request(vec![pb_pose(&[3])]))
        .await
        .expect_err("refused");
    assert_eq!(refused.code(), Code::Unavailable, "{refused:?}");
    held.await.unwrap().expect("admitted work answered");
    drop(health);
    drop(c2);
    tokio::time::timeout(Duration::from_secs(8), server.task.take().unwrap())
        .await
        .expect("stops")
        .unwrap()
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_resource_exhausted() {
    let server = start(holding(Duration::from_millis(700), 1)).await;
    let mut c1 = grpc_client(server.grpc).await;
    let mut c2 = grpc_client(server.grpc).await;
    let first = tokio::spawn(async move { c1.complete(pb_request(vec![pb_pose(&[3])])).await });
    tokio::time::sleep(Duration::from_millis(150)).await;
    let t = Instant::now();
    let e = c2
        .complete(pb_request(vec![pb_pose(&[3])]))
        .await
        .expect_err("overloaded");
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(t.elapsed() < Duration::from_millis(300));
    first.await.unwrap().expect("admitted request answered");
    // Deadlines: tests/faults.rs (with a client that does not race the server's answer).
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_answers_in_flight_frames_then_ends_the_stream() {
    let mut server = start(holding(Duration::from_millis(600), 64)).await;
    let mut c = grpc_client(server.grpc).await;
    let (tx, rx) = mpsc::channel(8);
    let mut answers = c
        .complete_stream(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    for i in 0..2u64 {
        tx.send(CompleteStreamRequest {
            frame_id: i,
            request: Some(pb_request(vec![pb_pose(&[3])])),
        })
        .await
        .unwrap();
    }
    tokio::time::sleep(Duration::from_millis(150)).await;
    server.begin_shutdown();
    for i in 0..2u64 {
        let a = answers.message().await.expect("answer").expect("frame");
        assert_eq!(a.frame_id, i);
        assert!(matches!(a.result, Some(FrameResult::Response(_))), "{a:?}");
    }
    let end = answers.message().await.expect_err("stream ends");
    assert_eq!(end.code(), Code::Unavailable, "{end:?}");
    drop(tx);
    tokio::time::timeout(Duration::from_secs(8), server.task.take().unwrap())
        .await
        .expect("stops")
        .unwrap()
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn layouts_over_grpc() {
    let server = start(TestConfig::default()).await;
    let mut c = grpc_client(server.grpc).await;
    let body25 = Pose {
        keypoints: (0..25)
            .map(|i| Keypoint {
                x: 100.0 + 7.0 * i as f64,
                y: 200.0 + 13.0 * i as f64,
                c: if i == 10 || i == 8 { 0.0 } else { 0.8 },
            })
            .collect(),
        bbox: None,
    };
    let resp = c
        .complete(CompleteRequest {
            layout: Layout::Body25 as i32,
            min_confidence: 0.0,
            poses: vec![body25.clone()],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.layout, Layout::Body25 as i32);
    let p = &resp.poses[0];
    assert_eq!(p.keypoints.len(), 25);
    assert!(
        p.imputed[10] && !p.imputed[8],
        "r_knee completed, mid_hip never"
    );
    assert_eq!(p.keypoints[8], body25.keypoints[8]);
    for j in 19..25 {
        assert_eq!(p.keypoints[j], body25.keypoints[j]);
    }
    server.stop().await.unwrap();
}

/// A hostile client: request messages that cannot be decoded, broken gRPC frames, a missing
/// message and one over the limit are each answered INVALID_ARGUMENT (OUT_OF_RANGE over the
/// limit), never INTERNAL (the model failing), with the caller's request id echoed; each is
/// counted under `outcome="invalid"` on its route; the server goes on serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_messages_are_the_callers_fault() {
    let server = start(TestConfig::default()).await;
    let good = pb_request(vec![pb_pose(&[4])]).encode_to_vec();
    let mut noise = Vec::with_capacity(64);
    let mut x: u32 = 0x1234_5678;
    for _ in 0..64 {
        x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        noise.push((x >> 24) as u8);
    }
    let mut nested = Vec::new();
    for _ in 0..200 {
        nested.push((15 << 3) | 3); // start group, field 15 (unknown)
    }
    let framed = raw_grpc::frame;
    let cases: Vec<(&str, Vec<u8>, i32)> = vec![
        ("random bytes", framed(&noise), 3),
        ("truncated message", framed(&good[..good.len() / 2]), 3),
        // poses (field 3) as a varint
        ("wrong wire type", framed(&[3 << 3, 1]), 3),
        (
            "overlong varint",
            framed(&[
                1 << 3,
                0xff,
                0xff,
                0xff,
                0xff,
                0xff,
                0xff,
                0xff,
                0xff,
                0xff,
                0xff,
                0x01,
            ]),
            3,
        ),
        (
            "length past the end",
            framed(&[(3 << 3) | 2, 100, 1, 2, 3]),
            3,
        ),
        ("deeply nested unknown group", framed(&nested), 3),
        ("no message", Vec::new(), 3),
        (
            "frame longer than the body",
            framed(&good)[..good.len() / 2].to_vec(),
            3,
        ),
        (
            "bad compression flag",
            {
                let mut f = framed(&good);
                f[0] = 7;
                f
            },
            3,
        ),
        ("message over the limit", framed(&vec![0u8; 300 * 1024]), 11),
    ];
    let series = |route: &str, outcome: &str| {
        format!(
            "sdr_gain_requests_total{{outcome=\"{outcome}\",route=\"{route}\",transport=\"grpc\"}}"
        )
    };
    let before = metric(&scrape(server.http).await, &series("Complete", "invalid")).unwrap_or(0.0);
    for (i, (what, body, code)) in cases.iter().enumerate() {
        let id = format!("hostile-{i}");
        let a = raw_grpc::call(
            server.grpc,
            "sdrgain.v1.PoseCompletion/Complete",
            &[("x-request-id", &id)],
            body.clone(),
        )
        .await;
        assert_eq!(a.status, *code, "{what}: {a:?}");
        assert!(!a.message.is_empty(), "{what}: a message says why");
        assert_eq!(
            a.headers.get("x-request-id").and_then(|v| v.to_str().ok()),
            Some(id.as_str()),
            "{what}: the request id is echoed"
        );
    }
    let text = scrape(server.http).await;
    assert_eq!(
        metric(&text, &series("Complete", "invalid")).unwrap_or(0.0) - before,
        cases.len() as f64,
        "every refused message is counted\n{text}"
    );
    assert_eq!(metric(&text, &series("Complete", "internal")), None);

    // a stream whose second message cannot be decoded: the first is answered, then the
    // stream ends with INVALID_ARGUMENT, counted on CompleteStream
    let frame1 = CompleteStreamRequest {
        frame_id: 1,
        request: Some(pb_request(vec![pb_pose(&[4])])),
    };
    let mut body = framed(&frame1.encode_to_vec());
    body.extend(framed(&noise));
    let a = raw_grpc::call(
        server.grpc,
        "sdrgain.v1.PoseCompletion/CompleteStream",
        &[],
        body,
    )
    .await;
    assert_eq!(a.status, 3, "{a:?}");
    let answer = CompleteStreamResponse::decode(&a.body[5..]).expect("the first frame's answer");
    assert_eq!(answer.frame_id, 1);
    assert!(matches!(answer.result, Some(FrameResult::Response(_))));
    let id = a
        .headers
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    assert!(
        id.len() == 16 && id.bytes().all(|b| b.is_ascii_hexdigit()),
        "a fresh id: {id:?}"
    );
    let text = scrape(server.http).await;
    assert_eq!(
        metric(&text, &series("CompleteStream", "invalid")),
        Some(1.0),
        "{text}"
    );

    // still serving, and still an ok answer for a good message
    let a = raw_grpc::call(
        server.grpc,
        "sdrgain.v1.PoseCompletion/Complete",
        &[],
        framed(&good),
    )
    .await;
    assert_eq!(a.status, 0, "{a:?}");
    server.stop().await.unwrap();
}
