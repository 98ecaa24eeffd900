//! Test poses: a real COCO person in OpenPose-18 order with chosen keypoints missing, as JSON
//! and as protobuf.

use sdr_gain::grpc::pb;

/// A complete standing person in OpenPose-18 order (pixels), taken from a COCO pose (the
/// server's self-check probe too).
pub const PERSON18: [[f64; 3]; 18] = sdr_gain::core::PROBE_POSE;

/// PERSON18 with the given OpenPose-18 keypoints missing (null).
pub fn person18_missing(missing: &[usize]) -> Vec<Option<[f64; 3]>> {
    PERSON18
        .iter()
        .enumerate()
        .map(|(i, k)| if missing.contains(&i) { None } else { Some(*k) })
        .collect()
}

/// JSON for `person18_missing`.
pub fn pose_json(missing: &[usize]) -> serde_json::Value {
    serde_json::json!({ "keypoints": person18_missing(missing) })
}

/// PERSON18 with `missing` sent as OpenPose does (0, 0, 0), in protobuf.
pub fn pb_pose(missing: &[usize]) -> pb::Pose {
    pb::Pose {
        keypoints: person18_missing(missing)
            .into_iter()
            .map(|k| {
                let [x, y, c] = k.unwrap_or([0.0; 3]);
                pb::Keypoint { x, y, c }
            })
            .collect(),
        bbox: None,
    }
}

/// An OpenPose-18 request of `poses` (threshold 0), in protobuf.
pub fn pb_request(poses: Vec<pb::Pose>) -> pb::CompleteRequest {
    pb::CompleteRequest {
        layout: pb::Layout::Openpose18 as i32,
        min_confidence: 0.0,
        poses,
    }
}

/// An OpenPose-18 request of `n` copies of PERSON18 missing `missing`, in protobuf.
pub fn pb_copies(n: usize, missing: &[usize]) -> pb::CompleteRequest {
    pb_request(vec![pb_pose(missing); n])
}
