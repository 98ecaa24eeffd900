//! The gRPC answers, written as `sdrgain.v1` protobuf straight from the core's response.
//!
//! Going through the generated `pb::CompleteResponse` costs, per pose, four vectors, a
//! string and one vector per imputed keypoint's radii, then prost's walk over all of them
//! for their lengths and again for their bytes: half of the encoding's time (`cargo bench
//! --bench pipeline`, "encode protobuf answer"). [`Answer`] and [`StreamAnswer`] are the
//! same bytes written from the core's response in the request's `encode` stage; the
//! server's generated service sends them in place of the generated types (`build.rs`),
//! and clients decode them as the generated ones. The schema is thus written twice, here
//! and in the proto: the tests hold this copy to prost's encoding of [`convert::to_pb`],
//! byte for byte.

use bytes::{Buf, BufMut};
use prost::{
    DecodeError, Message,
    encoding::{
        DecodeContext, WireType, encode_key, encode_varint, encoded_len_varint, skip_field,
    },
};

use super::{convert, pb};
use crate::{
    core::{CompleteResponse, CompletedPose, Radius},
    transforms::Status,
};

/// `sdrgain.v1.CompleteResponse`, encoded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Answer(Vec<u8>);

impl Answer {
    /// The core's answer as the message.
    pub fn new(resp: &CompleteResponse) -> Answer {
        let mut bytes = Vec::with_capacity(response_len(resp));
        encode_response(resp, &mut bytes);
        Answer(bytes)
    }

    /// The message's bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.0
    }
}

/// `sdrgain.v1.CompleteStreamResponse`, encoded: one frame's answer or its error.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamAnswer(Vec<u8>);

impl StreamAnswer {
    /// The answer to frame `frame_id`: its response, or why it failed.
    pub fn new(frame_id: u64, result: Result<&CompleteResponse, &pb::Error>) -> StreamAnswer {
        let mut bytes = Vec::new();
        // a oneof member is written even when it is empty
        match result {
            Ok(resp) => {
                let len = response_len(resp);
                bytes.reserve(uint64_len(frame_id) + delimited_len(len));
                uint64(STREAM_FRAME_ID, frame_id, &mut bytes);
                encode_key(STREAM_RESPONSE, WireType::LengthDelimited, &mut bytes);
                encode_varint(len as u64, &mut bytes);
                encode_response(resp, &mut bytes);
            }
            Err(e) => {
                uint64(STREAM_FRAME_ID, frame_id, &mut bytes);
                prost::encoding::message::encode(STREAM_ERROR, e, &mut bytes);
            }
        }
        StreamAnswer(bytes)
    }

    /// The message's bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.0
    }
}

// Field numbers of sdrgain.proto.
const RESPONSE_MODEL: u32 = 1;
const RESPONSE_LAYOUT: u32 = 2;
const RESPONSE_POSES: u32 = 3;
const RESPONSE_RADIUS_LEVELS: u32 = 4;
const POSE_KEYPOINTS: u32 = 1;
const POSE_IMPUTED: u32 = 2;
const POSE_PARTS: u32 = 3;
const POSE_RADIUS: u32 = 4;
const PART_NAME: u32 = 1;
const PART_STATUS: u32 = 2;
const RADIUS_PIXELS: u32 = 1;
const STREAM_FRAME_ID: u32 = 1;
const STREAM_RESPONSE: u32 = 2;
const STREAM_ERROR: u32 = 3;

/// Length of a field's key (tag and wire type): one byte for every field number here.
const KEY: usize = 1;

/// Writes `resp` as `sdrgain.v1.CompleteResponse` (what prost writes for `to_pb(resp)`).
pub fn encode_response(resp: &CompleteResponse, buf: &mut impl BufMut) {
    string(RESPONSE_MODEL, &resp.model, buf);
    int32(RESPONSE_LAYOUT, convert::layout_pb(resp.layout) as i32, buf);
    for pose in &resp.poses {
        encode_key(RESPONSE_POSES, WireType::LengthDelimited, buf);
        encode_varint(pose_len(pose) as u64, buf);
        encode_pose(pose, buf);
    }
    packed_doubles(
        RESPONSE_RADIUS_LEVELS,
        resp.radius_levels.as_deref().unwrap_or(&[]),
        buf,
    );
}

/// The length of [`encode_response`]'s bytes.
pub fn response_len(resp: &CompleteResponse) -> usize {
    string_len(&resp.model)
        + int32_len(convert::layout_pb(resp.layout) as i32)
        + resp
            .poses
            .iter()
            .map(|p| delimited_len(pose_len(p)))
            .sum::<usize>()
        + packed_doubles_len(resp.radius_levels.as_deref().unwrap_or(&[]))
}

fn encode_pose(pose: &CompletedPose, buf: &mut impl BufMut) {
    for k in &pose.keypoints {
        let k = convert::keypoint_pb(k);
        encode_key(POSE_KEYPOINTS, WireType::LengthDelimited, buf);
        encode_varint(keypoint_len(&k) as u64, buf);
        double(1, k.x, buf);
        double(2, k.y, buf);
        double(3, k.c, buf);
    }
    if !pose.imputed.is_empty() {
        encode_key(POSE_IMPUTED, WireType::LengthDelimited, buf);
        encode_varint(pose.imputed.len() as u64, buf);
        for &b in &pose.imputed {
            buf.put_u8(u8::from(b));
        }
    }
    for &(name, status) in &pose.parts.0 {
        let status = status_value(status);
        encode_key(POSE_PARTS, WireType::LengthDelimited, buf);
        encode_varint((string_len(name) + int32_len(status)) as u64, buf);
        string(PART_NAME, name, buf);
        int32(PART_STATUS, status, buf);
    }
    for r in pose.radius.iter().flatten() {
        let pixels = pixels(r);
        encode_key(POSE_RADIUS, WireType::LengthDelimited, buf);
        encode_varint(packed_doubles_len(pixels) as u64, buf);
        packed_doubles(RADIUS_PIXELS, pixels, buf);
    }
}

fn pose_len(pose: &CompletedPose) -> usize {
    let keypoints: usize = pose
        .keypoints
        .iter()
        .map(|k| delimited_len(keypoint_len(&convert::keypoint_pb(k))))
        .sum();
    let imputed = if pose.imputed.is_empty() {
        0
    } else {
        delimited_len(pose.imputed.len())
    };
    let parts: usize = pose
        .parts
        .0
        .iter()
        .map(|&(name, status)| delimited_len(string_len(name) + int32_len(status_value(status))))
        .sum();
    let radius: usize = pose
        .radius
        .iter()
        .flatten()
        .map(|r| delimited_len(packed_doubles_len(pixels(r))))
        .sum();
    keypoints + imputed + parts + radius
}

/// A part's status as the enum's number.
fn status_value(status: Status) -> i32 {
    convert::status_pb(status) as i32
}

/// A keypoint's radii: none for a keypoint that is not imputed (an empty `Radius`).
fn pixels(r: &Option<Radius>) -> &[f64] {
    r.as_ref().map_or(&[], Radius::as_slice)
}

fn keypoint_len(k: &pb::Keypoint) -> usize {
    double_len(k.x) + double_len(k.y) + double_len(k.c)
}

// proto3 leaves a scalar field at its default (0, empty) out of the message, as prost does;
// -0.0 == 0.0, so it is left out too, and a NaN (never 0) is written.

fn double(tag: u32, v: f64, buf: &mut impl BufMut) {
    if v != 0.0 {
        encode_key(tag, WireType::SixtyFourBit, buf);
        buf.put_f64_le(v);
    }
}

fn double_len(v: f64) -> usize {
    if v != 0.0 { KEY + 8 } else { 0 }
}

fn int32(tag: u32, v: i32, buf: &mut impl BufMut) {
    if v != 0 {
        encode_key(tag, WireType::Varint, buf);
        // as protobuf's int32: a negative value is its 64-bit sign extension
        encode_varint(i64::from(v) as u64, buf);
    }
}

fn int32_len(v: i32) -> usize {
    if v != 0 {
        KEY + encoded_len_varint(i64::from(v) as u64)
    } else {
        0
    }
}

fn uint64(tag: u32, v: u64, buf: &mut impl BufMut) {
    if v != 0 {
        encode_key(tag, WireType::Varint, buf);
        encode_varint(v, buf);
    }
}

fn uint64_len(v: u64) -> usize {
    if v != 0 {
        KEY + encoded_len_varint(v)
    } else {
        0
    }
}

fn string(tag: u32, s: &str, buf: &mut impl BufMut) {
    if !s.is_empty() {
        encode_key(tag, WireType::LengthDelimited, buf);
        encode_varint(s.len() as u64, buf);
        buf.put_slice(s.as_bytes());
    }
}

fn string_len(s: &str) -> usize {
    if s.is_empty() {
        0
    } else {
        delimited_len(s.len())
    }
}

fn packed_doubles(tag: u32, vs: &[f64], buf: &mut impl BufMut) {
    if !vs.is_empty() {
        encode_key(tag, WireType::LengthDelimited, buf);
        encode_varint((8 * vs.len()) as u64, buf);
        for &v in vs {
            buf.put_f64_le(v);
        }
    }
}

fn packed_doubles_len(vs: &[f64]) -> usize {
    if vs.is_empty() {
        0
    } else {
        delimited_len(8 * vs.len())
    }
}

/// A length-delimited field of `len` bytes: key, length, bytes.
fn delimited_len(len: usize) -> usize {
    KEY + encoded_len_varint(len as u64) + len
}

// An encoded message is written as it is. Decoding skips every field: these types are
// only ever sent (clients decode the generated `pb` types), but prost's trait asks for it.
macro_rules! encoded_message {
    ($t:ty) => {
        impl Message for $t {
            fn encode_raw(&self, buf: &mut impl BufMut) {
                buf.put_slice(&self.0);
            }

            fn merge_field(
                &mut self,
                tag: u32,
                wire_type: WireType,
                buf: &mut impl Buf,
                ctx: DecodeContext,
            ) -> Result<(), DecodeError> {
                skip_field(wire_type, tag, buf, ctx)
            }

            fn encoded_len(&self) -> usize {
                self.0.len()
            }

            fn clear(&mut self) {
                self.0.clear();
            }
        }
    };
}

encoded_message!(Answer);
encoded_message!(StreamAnswer);

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::{
        core::Parts,
        layout::{Keypoint, Layout},
        transforms::MAX_LEVELS,
    };

    fn keypoint() -> impl Strategy<Value = Keypoint> {
        let coord = prop_oneof![
            Just(0.0),
            Just(-0.0),
            Just(f64::NAN),
            -1e6..1e6f64,
            any::<f64>()
        ];
        prop::option::of((coord.clone(), coord.clone(), coord).prop_map(|(x, y, c)| [x, y, c]))
    }

    fn radius() -> impl Strategy<Value = Option<Radius>> {
        let levels = 0..=MAX_LEVELS as u8;
        prop::option::of(
            (prop::array::uniform4(0.0..500.0f64), levels)
                .prop_map(|(values, levels)| Radius { values, levels }),
        )
    }

    fn status() -> impl Strategy<Value = Status> {
        prop_oneof![
            Just(Status::Imputed),
            Just(Status::Complete),
            Just(Status::TooFewObserved),
            Just(Status::Degenerate),
        ]
    }

    fn pose() -> impl Strategy<Value = CompletedPose> {
        (0..26usize).prop_flat_map(|n| {
            (
                prop::collection::vec(keypoint(), n),
                prop::collection::vec(any::<bool>(), n),
                prop::collection::vec(
                    (
                        prop_oneof![Just("pose"), Just("head"), Just("body"), Just("")],
                        status(),
                    ),
                    0..3,
                ),
                prop::option::of(prop::collection::vec(radius(), n)),
            )
                .prop_map(|(keypoints, imputed, parts, radius)| CompletedPose {
                    keypoints,
                    imputed,
                    parts: Parts(parts),
                    radius,
                })
        })
    }

    fn response() -> impl Strategy<Value = CompleteResponse> {
        (
            prop_oneof![Just("sdr-gain-coco@2.3.0"), Just(""), Just("m")],
            prop_oneof![
                Just(Layout::Openpose18),
                Just(Layout::Coco17),
                Just(Layout::Body25)
            ],
            prop::option::of(prop::collection::vec(0.0..1.0f64, 0..3)),
            prop::collection::vec(pose(), 0..5),
        )
            .prop_map(|(model, layout, levels, poses)| CompleteResponse {
                model: model.into(),
                layout,
                radius_levels: levels.map(Into::into),
                poses,
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        /// The answer's bytes are prost's for the generated message of the same answer.
        #[test]
        fn an_answer_is_encoded_as_prost_encodes_the_generated_message(resp in response()) {
            let want = convert::to_pb(&resp).encode_to_vec();
            prop_assert_eq!(response_len(&resp), want.len());
            let answer = Answer::new(&resp);
            prop_assert_eq!(answer.as_bytes(), &want[..]);
            prop_assert_eq!(answer.encode_to_vec(), want);
        }

        /// So is a stream frame's, with its response or its error.
        #[test]
        fn a_stream_answer_is_encoded_as_prost_encodes_the_generated_message(
            resp in response(),
            frame_id in prop_oneof![Just(0u64), any::<u64>()],
            failed in any::<bool>(),
        ) {
            use pb::complete_stream_response::Result as R;
            let error = pb::Error { code: 3, reason: "invalid".into(), message: "poses: x".into() };
            let (ours, theirs) = if failed {
                (Err(&error), R::Error(error.clone()))
            } else {
                (Ok(&resp), R::Response(convert::to_pb(&resp)))
            };
            let want = pb::CompleteStreamResponse { frame_id, result: Some(theirs) }.encode_to_vec();
            let answer = StreamAnswer::new(frame_id, ours);
            prop_assert_eq!(answer.as_bytes(), &want[..]);
            prop_assert_eq!(answer.encode_to_vec(), want);
        }
    }

    /// What a client decodes from the bytes is the generated message, field for field.
    #[test]
    fn a_client_decodes_the_answer_into_the_generated_message() {
        let resp = CompleteResponse {
            model: "sdr-gain-coco@2.3.0".into(),
            layout: Layout::Coco17,
            radius_levels: Some(vec![0.5, 0.9].into()),
            poses: vec![CompletedPose {
                keypoints: vec![Some([1.5, -2.0, 0.9]), None, Some([0.0, 3.0, 0.0])],
                imputed: vec![false, false, true],
                parts: Parts(vec![("pose", Status::Imputed)]),
                radius: Some(vec![
                    None,
                    None,
                    Some(Radius {
                        values: [4.0, 9.0, 0.0, 0.0],
                        levels: 2,
                    }),
                ]),
            }],
        };
        let decoded = pb::CompleteResponse::decode(Answer::new(&resp).as_bytes()).expect("decodes");
        assert_eq!(decoded, convert::to_pb(&resp));
        assert_eq!(decoded.poses[0].radius[2].pixels, vec![4.0, 9.0]);
        assert!(decoded.poses[0].radius[0].pixels.is_empty());
    }
}
