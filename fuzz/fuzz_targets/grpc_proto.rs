//! gRPC `Complete` and `CompleteStream`: raw message bytes → prost decode of
//! `sdrgain.v1.CompleteRequest` and of `sdrgain.v1.CompleteStreamRequest` →
//! `grpc::convert::from_pb` / `grpc::convert::from_pb_frame` → `core::validate` → the core's
//! pipeline with a stand-in model → `grpc::convert::to_pb` → encode → decode, and the
//! server's own encoding of the answer (`grpc::answer`).
//!
//! Checks: no panic; conversion and validation reject with INVALID_ARGUMENT only; a validated
//! request passes every pipeline invariant; the encoded answer carries the observed keypoints
//! bit for bit and the layout of the request; the server's bytes are prost's.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use sdr_gain::{
    core::{self, CompleteRequest},
    error::Error,
    grpc::{
        answer::Answer,
        convert::{from_pb, from_pb_frame, to_pb},
        pb,
    },
};
use sdr_gain_fuzz::{FakeModel, MAX_POSES, check_pipeline, response, shipped_specs};

fn check(data: &[u8], converted: Result<CompleteRequest, Error>) {
    let req = match converted.and_then(|r| core::validate(&r, MAX_POSES).map(|()| r)) {
        Ok(req) => req,
        Err(e) => {
            assert!(matches!(e, Error::InvalidArgument { .. }), "{e:?}");
            assert_eq!(e.code(), "invalid_argument");
            return;
        }
    };
    let mut model = FakeModel::from_input(data);
    let poses = check_pipeline(&req, shipped_specs(), true, &mut |_, _| model.output());
    let resp = response(&req, poses);
    let answer = to_pb(&resp);
    assert_ne!(answer.layout, 0, "the answer names its layout");
    check_answer(&req, &answer, true);
    // What the server sends: its own encoding of the answer, prost's byte for byte.
    let bytes = answer.encode_to_vec();
    assert_eq!(Answer::new(&resp).as_bytes(), bytes.as_slice());
    // On the wire: prost writes a proto3 double only when it is `!= 0.0`, so -0.0 arrives as
    // +0.0 (tokio-rs/prost#1177; the protobuf spec says -0 should be written). Equal as numbers.
    let wire = pb::CompleteResponse::decode(bytes.as_slice()).expect("the answer decodes");
    check_answer(&req, &wire, false);
}

/// Observed keypoints as sent (bit for bit, or with `-0.0` read as `+0.0` unless `exact`),
/// imputed ones finite with the sent confidence.
fn check_answer(req: &CompleteRequest, answer: &pb::CompleteResponse, exact: bool) {
    let same = |a: f64, b: f64| a.to_bits() == b.to_bits() || (!exact && a == 0.0 && b == 0.0);
    assert_eq!(answer.poses.len(), req.poses.len());
    for (pose, sent) in answer.poses.iter().zip(&req.poses) {
        assert_eq!(pose.keypoints.len(), sent.keypoints.len());
        assert_eq!(pose.imputed.len(), sent.keypoints.len());
        for ((kp, flag), sent_kp) in pose
            .keypoints
            .iter()
            .zip(&pose.imputed)
            .zip(&sent.keypoints)
        {
            let [x, y, c] = sent_kp.expect("gRPC keypoints are never null");
            if *flag {
                assert!(kp.x.is_finite() && kp.y.is_finite());
                assert!(same(kp.c, c), "confidence {} sent {c}", kp.c);
            } else {
                assert!(
                    same(kp.x, x) && same(kp.y, y) && same(kp.c, c),
                    "{kp:?} not answered as sent: {:?}",
                    [x, y, c]
                );
            }
        }
    }
}

fuzz_target!(|data: &[u8]| {
    if let Ok(msg) = pb::CompleteRequest::decode(data) {
        check(data, from_pb(msg));
    }
    if let Ok(frame) = pb::CompleteStreamRequest::decode(data) {
        check(data, from_pb_frame(frame));
    }
});
