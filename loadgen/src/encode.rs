//! Request bodies, encoded once before the run so that encoding is not in the measured path:
//! request `j` carries poses `j·K … j·K + K − 1` of the pose set (cycling), as JSON for HTTP
//! or as protobuf for gRPC. A stream frame's body is its `request` field already encoded
//! (the frame number is prepended when it is sent, see [`crate::grpc_client::Frame`]).

use bytes::Bytes;
use prost::Message;
use sdr_gain::{
    grpc::{convert, pb},
    layout::Keypoint,
};
use serde::Serialize;

use crate::{cli::Protocol, poses::PoseSet};

/// At most this many poses are encoded in all (distinct bodies × poses per request), so a
/// large `--poses-per-request` cannot make the generator hold gigabytes of bodies.
const MAX_ENCODED_POSES: usize = 1_000_000;

/// The pre-encoded bodies of a run.
#[derive(Clone, Debug)]
pub struct Bodies {
    /// One body per distinct request; request `i` of the run sends `list[i % len]`.
    pub list: Vec<Bytes>,
    /// Poses in every request.
    pub poses_per_request: usize,
}

impl Bodies {
    /// Mean encoded size in bytes.
    pub fn mean_bytes(&self) -> f64 {
        let total: usize = self.list.iter().map(Bytes::len).sum();
        total as f64 / self.list.len().max(1) as f64
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// How many distinct requests cycle through `n` poses `k` at a time before repeating
/// (`n / gcd(n, k)`), capped so that at most [`MAX_ENCODED_POSES`] poses are encoded.
pub fn distinct_requests(n: usize, k: usize) -> usize {
    let exact = n / gcd(n, k).max(1);
    exact.min((MAX_ENCODED_POSES / k.max(1)).max(1)).max(1)
}

/// The poses of request `j`.
fn poses_of(set: &PoseSet, k: usize, j: usize) -> impl Iterator<Item = &[Keypoint]> {
    let n = set.poses.len();
    (0..k).map(move |p| set.poses[(j * k + p) % n].as_slice())
}

/// A `POST /v1/complete` body.
#[derive(Serialize)]
struct JsonRequest<'a> {
    /// Layout name.
    layout: &'static str,
    /// Missing-keypoint threshold.
    min_confidence: f64,
    /// The poses.
    poses: Vec<JsonPose<'a>>,
}

/// One pose of a JSON body.
#[derive(Serialize)]
struct JsonPose<'a> {
    /// `[x, y, c]` or null per keypoint.
    keypoints: &'a [Keypoint],
}

/// The protobuf request `j`. A missing (null) keypoint is sent as 0, 0, 0, as OpenPose does.
fn pb_request(set: &PoseSet, k: usize, j: usize) -> pb::CompleteRequest {
    pb::CompleteRequest {
        layout: convert::layout_pb(set.layout) as i32,
        min_confidence: set.min_confidence,
        poses: poses_of(set, k, j)
            .map(|kps| pb::Pose {
                keypoints: kps.iter().map(convert::keypoint_pb).collect(),
                bbox: None,
            })
            .collect(),
    }
}

/// The layout name `--refused` bodies carry: no layout of the service, so it refuses them.
pub const REFUSED_LAYOUT: &str = "refused-by-validation";

/// Encodes the bodies of a run for `protocol`, `k` poses per request; `refused` (HTTP): with
/// [`REFUSED_LAYOUT`] instead of the poses' layout.
pub fn encode(
    set: &PoseSet,
    k: usize,
    protocol: Protocol,
    refused: bool,
) -> Result<Bodies, String> {
    let count = distinct_requests(set.poses.len(), k);
    let mut list = Vec::with_capacity(count);
    for j in 0..count {
        let body = match protocol {
            Protocol::Http => {
                let req = JsonRequest {
                    layout: if refused {
                        REFUSED_LAYOUT
                    } else {
                        set.layout.as_str()
                    },
                    min_confidence: set.min_confidence,
                    poses: poses_of(set, k, j)
                        .map(|keypoints| JsonPose { keypoints })
                        .collect(),
                };
                serde_json::to_vec(&req).map_err(|e| format!("cannot encode request {j}: {e}"))?
            }
            Protocol::Grpc => pb_request(set, k, j).encode_to_vec(),
            // frame_id 0 is the default and not written, so this is exactly field 2.
            Protocol::GrpcStream => pb::CompleteStreamRequest {
                frame_id: 0,
                request: Some(pb_request(set, k, j)),
            }
            .encode_to_vec(),
        };
        list.push(Bytes::from(body));
    }
    Ok(Bodies {
        list,
        poses_per_request: k,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use sdr_gain::{CompleteRequest, json::parse_json, layout::Layout};

    fn set(n: usize) -> PoseSet {
        PoseSet {
            layout: Layout::Coco17,
            min_confidence: 0.25,
            poses: (0..n)
                .map(|i| vec![Some([i as f64, 1.5, 0.9]), None])
                .collect(),
            format: "requests",
        }
    }

    #[test]
    fn distinct_requests_cycle_exactly() {
        assert_eq!(distinct_requests(300, 1), 300);
        assert_eq!(distinct_requests(300, 256), 75);
        assert_eq!(distinct_requests(300, 300), 1);
        assert_eq!(distinct_requests(7, 3), 7);
        assert_eq!(
            distinct_requests(299, 100_000),
            10,
            "capped by MAX_ENCODED_POSES"
        );
    }

    #[test]
    fn json_bodies_are_service_requests_cycling_through_the_poses() {
        let b = encode(&set(5), 3, Protocol::Http, false).unwrap();
        assert_eq!(b.list.len(), 5);
        let second: CompleteRequest = parse_json(&b.list[1]).unwrap();
        assert_eq!(second.layout, Layout::Coco17);
        assert_eq!(second.min_confidence, 0.25);
        let firsts: Vec<f64> = second
            .poses
            .iter()
            .map(|p| p.keypoints[0].unwrap()[0])
            .collect();
        assert_eq!(firsts, vec![3.0, 4.0, 0.0]);
        assert_eq!(second.poses[0].keypoints[1], None);
    }

    #[test]
    fn refused_bodies_differ_only_in_the_layout() {
        let good = encode(&set(2), 1, Protocol::Http, false).unwrap();
        let bad = encode(&set(2), 1, Protocol::Http, true).unwrap();
        let text = String::from_utf8(bad.list[0].to_vec()).unwrap();
        assert!(text.contains(REFUSED_LAYOUT), "{text}");
        let swapped = String::from_utf8(good.list[0].to_vec())
            .unwrap()
            .replace("\"coco17\"", &format!("\"{REFUSED_LAYOUT}\""));
        assert_eq!(text, swapped);
        assert!(parse_json::<CompleteRequest>(&bad.list[0]).is_err());
    }

    #[test]
    fn protobuf_bodies_decode_to_the_same_poses() {
        let s = set(4);
        let b = encode(&s, 2, Protocol::Grpc, false).unwrap();
        let req = pb::CompleteRequest::decode(b.list[1].clone()).unwrap();
        assert_eq!(req.layout, pb::Layout::Coco17 as i32);
        assert_eq!(req.poses.len(), 2);
        assert_eq!(req.poses[0].keypoints[0].x, 2.0);
        let missing = &req.poses[0].keypoints[1];
        assert_eq!((missing.x, missing.y, missing.c), (0.0, 0.0, 0.0));

        let frames = encode(&s, 2, Protocol::GrpcStream, false).unwrap();
        let frame = pb::CompleteStreamRequest::decode(frames.list[1].clone()).unwrap();
        assert_eq!(frame.frame_id, 0);
        assert_eq!(frame.request, Some(req));
    }
}
