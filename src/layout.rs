//! Keypoint layouts and their conversion to and from the model's OpenPose-18 order
//! (docs/CONTRACT.md section 1).
//!
//! Inside the pipeline a pose is `[[x, y]; 18]` plus `[observed; 18]` in OpenPose-18 order.
//! On the way out, keypoints that were observed (or could not be completed) are copied from
//! the request unchanged, so only imputed keypoints are ever written.

use serde::{Deserialize, Serialize};

/// Number of keypoints in the canonical (model) layout.
pub const OP18_LEN: usize = 18;

/// Largest accepted pixel coordinate or confidence. Larger values are not pixels of any real
/// camera and would only lose precision in the float32 model boundary.
pub const MAX_COORDINATE: f64 = 1e6;

/// OpenPose-18 keypoint names, in model order.
pub const OPENPOSE18: [&str; 18] = [
    "nose",
    "neck",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "r_hip",
    "r_knee",
    "r_ankle",
    "l_hip",
    "l_knee",
    "l_ankle",
    "r_eye",
    "l_eye",
    "r_ear",
    "l_ear",
];

/// COCO-17 keypoint names, in COCO order.
pub const COCO17: [&str; 17] = [
    "nose",
    "l_eye",
    "r_eye",
    "l_ear",
    "r_ear",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
    "l_hip",
    "r_hip",
    "l_knee",
    "r_knee",
    "l_ankle",
    "r_ankle",
];

/// OpenPose BODY_25 keypoint names, in OpenPose order.
pub const BODY25: [&str; 25] = [
    "nose",
    "neck",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "mid_hip",
    "r_hip",
    "r_knee",
    "r_ankle",
    "l_hip",
    "l_knee",
    "l_ankle",
    "r_eye",
    "l_eye",
    "r_ear",
    "l_ear",
    "l_big_toe",
    "l_small_toe",
    "l_heel",
    "r_big_toe",
    "r_small_toe",
    "r_heel",
];

/// For each OpenPose-18 keypoint, its index in COCO-17 (`None`: the neck, derived).
const COCO17_SOURCE: [Option<usize>; 18] = [
    Some(0),
    None,
    Some(6),
    Some(8),
    Some(10),
    Some(5),
    Some(7),
    Some(9),
    Some(12),
    Some(14),
    Some(16),
    Some(11),
    Some(13),
    Some(15),
    Some(2),
    Some(1),
    Some(4),
    Some(3),
];

/// For each OpenPose-18 keypoint, its index in BODY_25.
const BODY25_SOURCE: [Option<usize>; 18] = [
    Some(0),
    Some(1),
    Some(2),
    Some(3),
    Some(4),
    Some(5),
    Some(6),
    Some(7),
    Some(9),
    Some(10),
    Some(11),
    Some(12),
    Some(13),
    Some(14),
    Some(15),
    Some(16),
    Some(17),
    Some(18),
];

/// For each OpenPose-18 keypoint, its own index.
const OPENPOSE18_SOURCE: [Option<usize>; 18] = [
    Some(0),
    Some(1),
    Some(2),
    Some(3),
    Some(4),
    Some(5),
    Some(6),
    Some(7),
    Some(8),
    Some(9),
    Some(10),
    Some(11),
    Some(12),
    Some(13),
    Some(14),
    Some(15),
    Some(16),
    Some(17),
];

/// OpenPose-18 index of the neck (derived for COCO-17).
const NECK: usize = 1;
/// COCO-17 indices of the right and left shoulder (the neck is their midpoint).
const COCO17_SHOULDERS: (usize, usize) = (6, 5);

/// A keypoint as sent: `[x, y, c]`, or `None` (JSON null) for "not detected at all".
pub type Keypoint = Option<[f64; 3]>;

/// An accepted keypoint layout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// OpenPose COCO-18, the model's own order.
    #[default]
    Openpose18,
    /// COCO-17 (no neck; it is derived from the shoulders).
    Coco17,
    /// OpenPose BODY_25 (mid_hip and feet pass through untouched).
    Body25,
}

impl Layout {
    /// Every layout, for listings.
    pub const ALL: [Layout; 3] = [Layout::Openpose18, Layout::Coco17, Layout::Body25];

    /// The name used in JSON and query strings.
    pub fn as_str(self) -> &'static str {
        match self {
            Layout::Openpose18 => "openpose18",
            Layout::Coco17 => "coco17",
            Layout::Body25 => "body25",
        }
    }

    /// Parses a layout name as used in JSON and query strings.
    pub fn parse(name: &str) -> Option<Layout> {
        Layout::ALL.into_iter().find(|l| l.as_str() == name)
    }

    /// Keypoint names of this layout, in order.
    pub fn names(self) -> &'static [&'static str] {
        match self {
            Layout::Openpose18 => &OPENPOSE18,
            Layout::Coco17 => &COCO17,
            Layout::Body25 => &BODY25,
        }
    }

    /// Number of keypoints of this layout.
    pub fn len(self) -> usize {
        self.names().len()
    }

    /// Always false: every layout has keypoints (here for clippy's `len_without_is_empty`).
    pub fn is_empty(self) -> bool {
        false
    }

    /// For each OpenPose-18 keypoint, its index in this layout (`None` when derived).
    pub fn source(self) -> &'static [Option<usize>; 18] {
        match self {
            Layout::Openpose18 => &OPENPOSE18_SOURCE,
            Layout::Coco17 => &COCO17_SOURCE,
            Layout::Body25 => &BODY25_SOURCE,
        }
    }
}

impl std::fmt::Display for Layout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Whether a keypoint counts as observed: present and `c > min_confidence` (CONTRACT 1).
#[inline]
pub fn is_observed(kp: &Keypoint, min_confidence: f64) -> bool {
    matches!(kp, Some([_, _, c]) if *c > min_confidence)
}

/// A pose in model order: pixel coordinates and which keypoints are observed.
/// Coordinates of missing keypoints are 0 and never read.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CanonicalPose {
    /// `[x, y]` per OpenPose-18 keypoint.
    pub xy: [[f64; 2]; OP18_LEN],
    /// Observed flag per OpenPose-18 keypoint.
    pub observed: [bool; OP18_LEN],
}

/// Converts a pose in `layout` (already checked to have `layout.len()` keypoints) to
/// OpenPose-18. COCO-17's neck is the shoulders' midpoint, observed only if both are.
pub fn to_openpose18(layout: Layout, keypoints: &[Keypoint], min_confidence: f64) -> CanonicalPose {
    let mut pose = CanonicalPose {
        xy: [[0.0; 2]; OP18_LEN],
        observed: [false; OP18_LEN],
    };
    for (i, src) in layout.source().iter().enumerate() {
        if let Some(s) = src {
            let kp = &keypoints[*s];
            if let Some([x, y, _]) = kp
                && is_observed(kp, min_confidence)
            {
                pose.xy[i] = [*x, *y];
                pose.observed[i] = true;
            }
        }
    }
    if layout == Layout::Coco17 {
        let (r, l) = COCO17_SHOULDERS;
        if let (Some([rx, ry, _]), Some([lx, ly, _])) = (keypoints[r], keypoints[l])
            && is_observed(&keypoints[r], min_confidence)
            && is_observed(&keypoints[l], min_confidence)
        {
            // Same arithmetic as the trainer: 0.5 * (r + l).
            pose.xy[NECK] = [0.5 * (rx + lx), 0.5 * (ry + ly)];
            pose.observed[NECK] = true;
        }
    }
    pose
}

/// Writes the completed pose back in the request's layout.
///
/// `completed` holds, per OpenPose-18 keypoint, the model's `[x, y]` where `imputed` is true.
/// Every other keypoint is copied from `sent` bit for bit (observed, or not completable).
/// Returns the keypoints and the per-keypoint imputed flags in `layout` order.
pub fn from_openpose18(
    layout: Layout,
    sent: &[Keypoint],
    completed: &[[f64; 2]; OP18_LEN],
    imputed: &[bool; OP18_LEN],
) -> (Vec<Keypoint>, Vec<bool>) {
    let mut out: Vec<Keypoint> = sent.to_vec();
    let mut flags = vec![false; sent.len()];
    for (i, src) in layout.source().iter().enumerate() {
        if let Some(s) = src
            && imputed[i]
        {
            // The confidence that was sent (0 for null): the model gives positions, not scores.
            let c = sent[*s].map_or(0.0, |k| k[2]);
            out[*s] = Some([completed[i][0], completed[i][1], c]);
            flags[*s] = true;
        }
    }
    (out, flags)
}

/// Per-keypoint values of the canonical pose (OpenPose-18) in `layout`'s order, for a pose of
/// `len` keypoints: `None` at keypoints the model does not have (BODY_25's mid_hip and feet).
pub fn to_layout<T: Copy>(
    layout: Layout,
    len: usize,
    values: &[Option<T>; OP18_LEN],
) -> Vec<Option<T>> {
    let mut out = vec![None; len];
    for (i, src) in layout.source().iter().enumerate() {
        if let Some(s) = src {
            out[*s] = values[i];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The index tables agree with the name tables (the trainer maps by name).
    #[test]
    fn source_tables_match_names() {
        for layout in Layout::ALL {
            let names = layout.names();
            for (i, src) in layout.source().iter().enumerate() {
                let expected = names.iter().position(|n| *n == OPENPOSE18[i]);
                assert_eq!(*src, expected, "{layout} {}", OPENPOSE18[i]);
            }
        }
        assert_eq!(COCO17[COCO17_SHOULDERS.0], "r_shoulder");
        assert_eq!(COCO17[COCO17_SHOULDERS.1], "l_shoulder");
    }

    #[test]
    fn layout_names_parse() {
        for layout in Layout::ALL {
            assert_eq!(Layout::parse(layout.as_str()), Some(layout));
            let json = serde_json::to_string(&layout).unwrap();
            assert_eq!(json, format!("\"{}\"", layout.as_str()));
        }
        assert_eq!(Layout::parse("coco18"), None);
        assert_eq!(Layout::Openpose18.len(), 18);
        assert_eq!(Layout::Coco17.len(), 17);
        assert_eq!(Layout::Body25.len(), 25);
    }

    fn pose(layout: Layout) -> Vec<Keypoint> {
        (0..layout.len())
            .map(|i| Some([10.0 + i as f64, 100.0 + 2.0 * i as f64, 0.9]))
            .collect()
    }

    #[test]
    fn observed_rule() {
        assert!(!is_observed(&None, 0.0));
        assert!(!is_observed(&Some([1.0, 1.0, 0.0]), 0.0));
        assert!(is_observed(&Some([1.0, 1.0, 0.01]), 0.0));
        assert!(!is_observed(&Some([1.0, 1.0, 0.3]), 0.3));
    }

    #[test]
    fn coco17_neck_is_shoulder_midpoint() {
        let kps = pose(Layout::Coco17);
        let p = to_openpose18(Layout::Coco17, &kps, 0.0);
        assert!(p.observed[NECK]);
        assert_eq!(p.xy[NECK], [0.5 * (16.0 + 15.0), 0.5 * (112.0 + 110.0)]);
        assert_eq!(p.xy[0], [10.0, 100.0]);
        assert_eq!(p.xy[2], [16.0, 112.0]); // r_shoulder = coco 6
        let mut kps2 = kps.clone();
        kps2[5] = Some([15.0, 110.0, 0.0]);
        let p2 = to_openpose18(Layout::Coco17, &kps2, 0.0);
        assert!(!p2.observed[NECK]);
        assert!(!p2.observed[5]);
    }

    #[test]
    fn min_confidence_and_null() {
        let mut kps = pose(Layout::Openpose18);
        kps[3] = None;
        kps[4] = Some([1.0, 2.0, 0.2]);
        let p = to_openpose18(Layout::Openpose18, &kps, 0.25);
        assert!(!p.observed[3] && !p.observed[4] && p.observed[5]);
        assert_eq!(p.xy[3], [0.0, 0.0]);
    }

    #[test]
    fn round_trip_without_imputation_is_identity() {
        for layout in Layout::ALL {
            let kps = pose(layout);
            let p = to_openpose18(layout, &kps, 0.0);
            let (out, flags) = from_openpose18(layout, &kps, &p.xy, &[false; 18]);
            assert_eq!(out, kps);
            assert!(flags.iter().all(|f| !f));
        }
    }

    #[test]
    fn body25_extras_pass_through_and_imputed_written() {
        let mut kps = pose(Layout::Body25);
        kps[10] = None; // r_knee
        kps[8] = Some([1.5, 2.5, 0.0]); // mid_hip, missing: stays as sent
        let mut completed = [[0.0; 2]; 18];
        let mut imputed = [false; 18];
        completed[9] = [7.0, 8.0]; // op18 r_knee
        imputed[9] = true;
        let (out, flags) = from_openpose18(Layout::Body25, &kps, &completed, &imputed);
        assert_eq!(out[10], Some([7.0, 8.0, 0.0]));
        assert!(flags[10]);
        assert_eq!(out[8], Some([1.5, 2.5, 0.0]));
        assert_eq!(&out[19..], &kps[19..]);
        assert_eq!(flags.iter().filter(|f| **f).count(), 1);
    }

    #[test]
    fn coco17_answer_drops_neck() {
        let kps = pose(Layout::Coco17);
        let mut imputed = [false; 18];
        imputed[NECK] = true; // even if the neck were imputed it has no slot in COCO-17
        let (out, flags) = from_openpose18(Layout::Coco17, &kps, &[[0.0; 2]; 18], &imputed);
        assert_eq!(out.len(), 17);
        assert_eq!(out, kps);
        assert!(flags.iter().all(|f| !f));
    }
}
