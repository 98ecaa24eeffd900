//! `POST /v1/openpose`: raw body bytes → `json::parse_json` (a `json::Document`: a JSON value, each
//! key of an object once) →
//! `http::openpose::openpose_request` for each layout → `core::validate` → the core's
//! pipeline with a stand-in model → `http::openpose::merge_openpose`.
//!
//! Checks: no panic; rejections are `invalid_json` / `invalid_argument`; a request read from
//! the document has the layout's keypoint count; the merged document differs from the sent one
//! only in the x, y of imputed keypoints and the added `pose_keypoints_2d_imputed`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sdr_gain::{
    core,
    error::Error,
    http::openpose::{merge_openpose, openpose_request},
    json::{Document, parse_json},
    layout::Layout,
};
use sdr_gain_fuzz::{FakeModel, MAX_POSES, check_pipeline, response, shipped_specs};
use serde_json::Value;

fn rejected(e: &Error) {
    assert!(
        matches!(e, Error::InvalidJson(_) | Error::InvalidArgument { .. }),
        "{e:?}"
    );
}

fuzz_target!(|data: &[u8]| {
    let doc: Value = match parse_json(data) {
        Ok(Document(doc)) => doc,
        Err(e) => return rejected(&e),
    };
    for layout in Layout::ALL {
        for min_confidence in [0.0, 0.1] {
            let req = match openpose_request(&doc, layout, min_confidence) {
                Ok(Some(req)) => req,
                Ok(None) => continue,
                Err(e) => {
                    rejected(&e);
                    continue;
                }
            };
            assert!(req.poses.iter().all(|p| p.keypoints.len() == layout.len()));
            if let Err(e) = core::validate(&req, MAX_POSES) {
                rejected(&e);
                continue;
            }
            let mut model = FakeModel::from_input(data);
            let poses = check_pipeline(&req, shipped_specs(), true, &mut |_, _| model.output());
            let flags: Vec<Vec<bool>> = poses.iter().map(|p| p.imputed.clone()).collect();
            let mut merged = doc.clone();
            merge_openpose(&mut merged, response(&req, poses));
            check_merge(&doc, &merged, &flags);
        }
    }
});

/// Only imputed x, y and the added flags differ.
fn check_merge(doc: &Value, merged: &Value, flags: &[Vec<bool>]) {
    let (Some(a), Some(b)) = (doc.as_object(), merged.as_object()) else {
        panic!("the document stopped being an object");
    };
    assert_eq!(a.len(), b.len());
    for (key, value) in a {
        if key != "people" {
            assert_eq!(Some(value), b.get(key), "field {key} changed");
        }
    }
    let before = doc["people"].as_array().expect("people");
    let after = merged["people"].as_array().expect("people");
    assert_eq!(before.len(), after.len());
    for ((p, q), f) in before.iter().zip(after).zip(flags) {
        let (Some(p), Some(q)) = (p.as_object(), q.as_object()) else {
            panic!("a person stopped being an object");
        };
        for (key, value) in p {
            if key != "pose_keypoints_2d" && key != "pose_keypoints_2d_imputed" {
                assert_eq!(Some(value), q.get(key), "person field {key} changed");
            }
        }
        assert_eq!(q["pose_keypoints_2d_imputed"], Value::from(f.clone()));
        let (x, y) = (
            p["pose_keypoints_2d"].as_array().expect("flat"),
            q["pose_keypoints_2d"].as_array().expect("flat"),
        );
        assert_eq!(x.len(), y.len());
        for (i, (u, v)) in x.iter().zip(y).enumerate() {
            if f[i / 3] && i % 3 < 2 {
                assert!(v.as_f64().is_some_and(f64::is_finite), "imputed value {v}");
            } else {
                assert_eq!(u, v, "pose_keypoints_2d[{i}] changed");
            }
        }
    }
}
