//! The transforms: arbitrary keypoints in every layout (NaN, ±inf, huge, negative,
//! subnormal, missing, null) with arbitrary but manifest-valid part constants → layout
//! conversion → forward transform per part → inverse with arbitrary model outputs in [0, 1]
//! (optionally non-finite) → merge → the request's layout.
//!
//! Input format (`sdr_gain_fuzz::Reader`; zeros past the end):
//! 1. flags byte: layout = `Layout::ALL[b % 3]`; bit 2: custom part constants; bit 3: the
//!    model may answer non-finite values;
//! 2. `min_confidence` (a `Reader::value`);
//! 3. with bit 2, per part of the shipped manifest: `span` value, `min_observed` byte, `min_extent_px`
//!    value; used only if the service's manifest validation accepts them (else the shipped ones);
//! 4. per keypoint of the layout: a byte (`% 4 == 0`: null), else x, y, c values;
//! 5. a byte: odd: the person box follows, x_min, y_min, x_max, y_max values (else none);
//! 6. model outputs as u16 / 65535 (with bit 3, 0xFFF0.. give NaN, +inf, -inf).
//!
//! Checks (`sdr_gain_fuzz::check_pipeline`): no panic for any input; observed keypoints are
//! never altered and only missing ones of imputed parts are written; and for requests that
//! pass `core::validate`, finite transforms and forward∘inverse = identity on the observed
//! keypoints within rounding.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sdr_gain::{
    core::{self, CompleteRequest, Pose},
    layout::Layout,
    transforms::PartSpec,
};
use sdr_gain_fuzz::{
    MAX_POSES, Reader, check_pipeline, shipped_raw_manifest, shipped_specs, validate_manifest,
};

fuzz_target!(|data: &[u8]| {
    let mut r = Reader::new(data);
    let flags = r.u8();
    let layout = Layout::ALL[usize::from(flags) % 3];
    let custom = flags & 0x04 != 0;
    let nonfinite = flags & 0x08 != 0;
    let min_confidence = r.value();
    let mut specs: Vec<PartSpec> = shipped_specs().to_vec();
    if custom {
        let mut raw = shipped_raw_manifest().clone();
        for part in &mut raw.parts {
            part.span = r.value();
            part.min_observed = usize::from(r.u8());
            part.min_extent_px = r.value();
        }
        if let Some(s) = validate_manifest(raw) {
            specs = s;
        }
    }
    let keypoints = (0..layout.len())
        .map(|_| {
            if r.u8().is_multiple_of(4) {
                None
            } else {
                Some([r.value(), r.value(), r.value()])
            }
        })
        .collect();
    let bbox = (r.u8() % 2 == 1).then(|| [r.value(), r.value(), r.value(), r.value()]);
    let req = CompleteRequest {
        layout,
        min_confidence,
        poses: vec![Pose { keypoints, bbox }],
    };
    let valid = core::validate(&req, MAX_POSES).is_ok();
    let mut model = |_: usize, _: usize| {
        let v = r.u16();
        match v {
            0xFFF0.. if nonfinite => {
                [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][usize::from(v % 3)]
            }
            _ => f32::from(v) / 65535.0,
        }
    };
    check_pipeline(&req, &specs, valid, &mut model);
});
