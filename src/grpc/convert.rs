//! Conversions between the protobuf messages of `sdrgain.v1` and the core's requests,
//! answers and errors (the same rules as the JSON API).

use super::pb;
use crate::{
    core::{self, CompleteRequest, CompleteResponse},
    error::Error,
    layout::{Keypoint, Layout},
    transforms::Status as PartStatus,
};

/// Converts a protobuf request to the core's request (the same rules as JSON).
pub fn from_pb(req: pb::CompleteRequest) -> Result<CompleteRequest, Error> {
    let layout = match req.layout {
        0 | 1 => Layout::Openpose18,
        2 => Layout::Coco17,
        3 => Layout::Body25,
        other => {
            return Err(Error::invalid(
                "layout",
                format!(
                    "unknown layout value {other}; expected LAYOUT_OPENPOSE18 (1), \
                     LAYOUT_COCO17 (2) or LAYOUT_BODY25 (3)"
                ),
            ));
        }
    };
    Ok(CompleteRequest {
        layout,
        min_confidence: req.min_confidence,
        poses: req
            .poses
            .into_iter()
            .map(|p| core::Pose {
                keypoints: p
                    .keypoints
                    .into_iter()
                    .map(|k| Some([k.x, k.y, k.c]))
                    .collect(),
                bbox: p.bbox.map(|b| [b.x_min, b.y_min, b.x_max, b.y_max]),
            })
            .collect(),
    })
}

/// Converts one frame of `CompleteStream` to the core's request: the frame must carry a
/// request, which follows the rules of [`from_pb`]. (The frame id is echoed, not interpreted.)
pub fn from_pb_frame(frame: pb::CompleteStreamRequest) -> Result<CompleteRequest, Error> {
    let req = frame
        .request
        .ok_or_else(|| Error::invalid("request", "every frame needs a request"))?;
    from_pb(req)
}

/// A layout as protobuf.
pub fn layout_pb(layout: Layout) -> pb::Layout {
    match layout {
        Layout::Openpose18 => pb::Layout::Openpose18,
        Layout::Coco17 => pb::Layout::Coco17,
        Layout::Body25 => pb::Layout::Body25,
    }
}

/// A part's status as protobuf.
pub fn status_pb(status: PartStatus) -> pb::PartStatus {
    match status {
        PartStatus::Imputed => pb::PartStatus::Imputed,
        PartStatus::Complete => pb::PartStatus::Complete,
        PartStatus::TooFewObserved => pb::PartStatus::TooFewObserved,
        PartStatus::Degenerate => pb::PartStatus::DegenerateExtent,
    }
}

/// A keypoint as protobuf, which has no null: a keypoint not given is `(0, 0, 0)`, whose
/// `c = 0` makes it missing.
pub fn keypoint_pb(k: &Keypoint) -> pb::Keypoint {
    let [x, y, c] = k.unwrap_or([0.0; 3]);
    pb::Keypoint { x, y, c }
}

/// Converts the core's response to protobuf (by reference: every field is copied into the
/// message's own vectors either way). The server sends `grpc::answer::Answer` instead, the
/// same bytes written without this message; this is the reference its tests hold it to.
pub fn to_pb(resp: &CompleteResponse) -> pb::CompleteResponse {
    pb::CompleteResponse {
        model: resp.model.to_string(),
        layout: layout_pb(resp.layout) as i32,
        poses: resp
            .poses
            .iter()
            .map(|p| pb::CompletedPose {
                // gRPC requests carry no nulls, so every keypoint of the answer is present
                keypoints: p.keypoints.iter().map(keypoint_pb).collect(),
                imputed: p.imputed.clone(),
                parts: p
                    .parts
                    .0
                    .iter()
                    .map(|&(name, status)| pb::PartResult {
                        name: name.to_string(),
                        status: status_pb(status) as i32,
                    })
                    .collect(),
                radius: p
                    .radius
                    .iter()
                    .flatten()
                    .map(|r| pb::Radius {
                        pixels: r.map_or_else(Vec::new, |r| r.as_slice().to_vec()),
                    })
                    .collect(),
            })
            .collect(),
        radius_levels: resp
            .radius_levels
            .as_deref()
            .map_or_else(Vec::new, <[f64]>::to_vec),
    }
}

/// A stream frame's error answer: the gRPC code, the wire code and the message.
pub fn error_pb(e: &Error) -> pb::Error {
    pb::Error {
        code: e.grpc_code() as i32,
        reason: e.code().to_string(),
        message: e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bbox_is_converted_when_set() {
        let pose = |bbox| pb::Pose {
            keypoints: vec![pb::Keypoint {
                x: 1.0,
                y: 2.0,
                c: 0.5,
            }],
            bbox,
        };
        let req = from_pb(pb::CompleteRequest {
            layout: 0,
            min_confidence: 0.0,
            poses: vec![
                pose(Some(pb::BoundingBox {
                    x_min: 1.0,
                    y_min: 2.0,
                    x_max: 3.0,
                    y_max: 4.0,
                })),
                pose(None),
            ],
        })
        .unwrap();
        assert_eq!(req.poses[0].bbox, Some([1.0, 2.0, 3.0, 4.0]));
        assert_eq!(req.poses[1].bbox, None);
    }

    #[test]
    fn unknown_layout_is_invalid() {
        let e = from_pb(pb::CompleteRequest {
            layout: 9,
            min_confidence: 0.0,
            poses: vec![],
        })
        .unwrap_err();
        assert!(e.to_string().starts_with("layout: unknown layout value 9"));
        assert_eq!(e.grpc_code(), tonic::Code::InvalidArgument);
    }
}
