//! The model manifest (operator-supplied): raw file bytes → UTF-8 (as `Manifest::load` reads
//! it) → `manifest::Manifest::parse` (serde + contract validation).
//!
//! Checks: no panic; a rejection is `StartupError::Manifest` naming the file; an accepted
//! manifest has uniquely named, disjoint parts with anchors inside them, part constants and
//! radius levels in range,
//! ONNX files inside the model directory and 64-digit lowercase digests; and its part
//! constants work: probe poses (ordinary, spanning the whole 0..1e6 range, tiny) go through
//! the pipeline with every invariant of `sdr_gain_fuzz::check_pipeline`.
#![no_main]

use std::{path::Path, sync::OnceLock};

use libfuzzer_sys::fuzz_target;
use sdr_gain::{
    StartupError,
    core::{CompleteRequest, Pose},
    layout::{Keypoint, Layout, MAX_COORDINATE, OPENPOSE18},
    manifest::{MAX_SPAN, MIN_EXTENT_FLOOR, Manifest},
    transforms::PartSpec,
};
use sdr_gain_fuzz::check_pipeline;

/// Poses with keypoints missing in both parts: ordinary (the README's example), spanning the
/// whole coordinate range, and about one pixel wide.
fn probes() -> &'static [CompleteRequest] {
    static PROBES: OnceLock<Vec<CompleteRequest>> = OnceLock::new();
    PROBES.get_or_init(|| {
        let readme: Vec<Keypoint> = vec![
            Some([169.0, 345.0, 0.9]),
            Some([149.5, 393.5, 0.9]),
            Some([128.0, 398.0, 0.9]),
            Some([121.0, 457.0, 0.8]),
            None,
            Some([171.0, 389.0, 0.9]),
            Some([185.0, 431.0, 0.8]),
            Some([190.0, 470.0, 0.7]),
            Some([133.0, 509.0, 0.9]),
            Some([130.0, 565.0, 0.8]),
            Some([128.0, 615.0, 0.05]),
            Some([160.0, 506.0, 0.9]),
            Some([164.0, 560.0, 0.8]),
            Some([166.0, 610.0, 0.7]),
            Some([162.0, 341.0, 0.9]),
            Some([174.0, 339.0, 0.9]),
            Some([150.0, 348.0, 0.8]),
            None,
        ];
        let m = MAX_COORDINATE;
        let wide: Vec<Keypoint> = (0..18)
            .map(|i| match i {
                4 | 10 | 17 => None,
                _ if i % 2 == 0 => Some([0.0, m, 1.0]),
                _ => Some([m, 0.0, 1.0]),
            })
            .collect();
        let tiny: Vec<Keypoint> = (0..18)
            .map(|i| match i {
                4 | 10 | 17 => None,
                _ => Some([
                    500.0 + 0.1 * (i % 3) as f64,
                    500.0 + 0.1 * (i % 5) as f64,
                    1.0,
                ]),
            })
            .collect();
        [readme, wide, tiny]
            .into_iter()
            .map(|keypoints| CompleteRequest {
                layout: Layout::Openpose18,
                min_confidence: 0.1,
                poses: vec![Pose {
                    keypoints,
                    bbox: None,
                }],
            })
            .collect()
    })
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return; // Manifest::load's read_to_string refuses it before parsing
    };
    let dir = Path::new("models/fuzz");
    let path = dir.join("manifest.json");
    let m = match Manifest::parse(text, dir, &path) {
        Ok(m) => m,
        Err(e) => {
            assert!(matches!(e, StartupError::Manifest { .. }), "{e:?}");
            assert!(
                e.to_string()
                    .starts_with("model manifest models/fuzz/manifest.json: ")
            );
            return;
        }
    };
    assert!(!m.name.is_empty() && !m.version.is_empty());
    assert_eq!(m.model_id(), format!("{}@{}", m.name, m.version));
    assert!(!m.parts.is_empty());
    let mut owner = [None::<&str>; OPENPOSE18.len()];
    let levels = m
        .parts
        .iter()
        .map(|p| &p.spec.radius_levels)
        .find(|l| !l.is_empty());
    for part in &m.parts {
        let s = &part.spec;
        assert_eq!(
            m.parts.iter().filter(|p| p.spec.name == s.name).count(),
            1,
            "part {} exactly once",
            s.name
        );
        for &k in &s.indices {
            let was = owner[k].replace(s.name);
            assert!(was.is_none(), "keypoint {k} in {was:?} and {}", s.name);
        }
        let (c, o) = s.anchors;
        assert!(c != o && c < s.n() && o < s.n(), "anchors {:?}", s.anchors);
        assert!((1.0..=MAX_SPAN).contains(&s.span), "span {}", s.span);
        assert!((1..=s.n()).contains(&s.min_observed));
        assert!((MIN_EXTENT_FLOOR..=MAX_COORDINATE).contains(&s.min_extent_px));
        if !s.radius_levels.is_empty() {
            assert_eq!(Some(&s.radius_levels), levels, "one set of radius levels");
            assert!(
                s.radius_levels.windows(2).all(|w| w[0] < w[1])
                    && s.radius_levels.iter().all(|&q| q > 0.0 && q < 1.0)
            );
        }
        assert_eq!(part.path.parent(), Some(dir), "{:?}", part.path);
        let digest = &part.sha256;
        assert!(
            digest.len() == 64
                && digest
                    .bytes()
                    .all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
        );
    }
    let specs: Vec<PartSpec> = m.parts.iter().map(|p| p.spec.clone()).collect();
    for req in probes() {
        check_pipeline(req, &specs, true, &mut |_, e| [0.0, 0.5, 1.0][e % 3]);
    }
});
