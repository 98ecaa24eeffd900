//! `POST /v1/complete` (and `sdr-gain complete`): raw body bytes → `json::parse_json` →
//! `core::validate` → the core's per-pose pipeline with a stand-in model → the JSON answer.
//!
//! Checks: no panic; a rejected body is `invalid_json` (400) or `invalid_argument` (422),
//! never a server fault; a parsed body is valid JSON; a validated request passes every
//! pipeline invariant (`sdr_gain_fuzz::check_pipeline`); the encoded answer decodes back to
//! the observed keypoints bit for bit and has no null where a keypoint was imputed.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sdr_gain::{
    core::{self, CompleteRequest},
    error::Error,
    json::parse_json,
};
use sdr_gain_fuzz::{FakeModel, MAX_POSES, check_pipeline, response, shipped_specs};
use serde_json::Value;

fuzz_target!(|data: &[u8]| {
    let req: CompleteRequest = match parse_json(data) {
        Ok(req) => req,
        Err(e) => {
            assert!(
                matches!(e, Error::InvalidJson(_) | Error::InvalidArgument { .. }),
                "{e:?}"
            );
            assert!(!e.is_server_fault());
            assert!(matches!(e.http_status().as_u16(), 400 | 422), "{e}");
            return;
        }
    };
    assert!(
        serde_json::from_slice::<Value>(data).is_ok(),
        "parse_json accepted what is not JSON"
    );
    if let Err(e) = core::validate(&req, MAX_POSES) {
        assert!(matches!(e, Error::InvalidArgument { .. }), "{e:?}");
        return;
    }
    let mut model = FakeModel::from_input(data);
    let poses = check_pipeline(&req, shipped_specs(), true, &mut |_, _| model.output());
    let answer = serde_json::to_vec(&response(&req, poses)).expect("the answer encodes");
    let answer: Value = serde_json::from_slice(&answer).expect("the answer is JSON");
    for (i, (pose, sent)) in answer["poses"]
        .as_array()
        .expect("poses")
        .iter()
        .zip(&req.poses)
        .enumerate()
    {
        let keypoints = pose["keypoints"].as_array().expect("keypoints");
        let imputed = pose["imputed"].as_array().expect("imputed");
        assert_eq!(keypoints.len(), sent.keypoints.len());
        for (j, (kp, sent_kp)) in keypoints.iter().zip(&sent.keypoints).enumerate() {
            let back: Option<[f64; 3]> = serde_json::from_value(kp.clone())
                .unwrap_or_else(|e| panic!("poses[{i}].keypoints[{j}] = {kp}: {e}"));
            if imputed[j] == Value::Bool(true) {
                assert!(back.is_some(), "poses[{i}].keypoints[{j}] imputed as null");
            } else {
                assert_eq!(
                    back.map(|v| v.map(f64::to_bits)),
                    sent_kp.map(|v| v.map(f64::to_bits)),
                    "poses[{i}].keypoints[{j}] not answered as sent"
                );
            }
        }
    }
});
