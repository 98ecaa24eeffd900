//! Separation, rotation, reduction, normalization and their inverses (docs/CONTRACT.md
//! sections 2-4 and 6), in float64, mirroring `trainer/sdrgain/transforms.py` operation by
//! operation so that the golden fixtures agree to rounding.
//!
//! Everything works on one pose and one part at a time into fixed-size arrays: no allocation
//! on the request path.

use serde::Serialize;

use crate::layout::{CanonicalPose, OP18_LEN};

/// Largest part vector length (2 × 18 keypoints); parts are at most the whole pose.
pub const MAX_D: usize = 2 * OP18_LEN;

/// The constants of one part, from the manifest (validated against CONTRACT sections 2 and 7).
#[derive(Clone, Debug, PartialEq)]
pub struct PartSpec {
    /// Part name from the manifest ("pose"; "head", "body"), interned for the process.
    pub name: &'static str,
    /// OpenPose-18 indices, in the order of the part's vector.
    pub indices: Vec<usize>,
    /// Rotation anchors as positions inside `indices`: (centre, other end).
    pub anchors: (usize, usize),
    /// Whether the part is rotated about its anchors; `false`: θ = 0, centre (0, 0) always.
    pub rotate: bool,
    /// Normalization span: the observed extent maps to 1/span of [0, 1].
    pub span: f64,
    /// Fewer observed keypoints than this: the part is not completed.
    pub min_observed: usize,
    /// Observed extent (rotated pixels) below this: the part is not completed.
    pub min_extent_px: f64,
    /// Probabilities of the model's uncertainty radii (CONTRACT section 5), increasing; empty
    /// when its output has no radius columns.
    pub radius_levels: Vec<f64>,
    /// Whether the model reads the person box (at the end of its `features`, CONTRACT section
    /// 5): one row of [`BOX_WIDTH`] values per pose, [`box_row`].
    pub box_input: bool,
}

impl PartSpec {
    /// Keypoints in the part.
    pub fn n(&self) -> usize {
        self.indices.len()
    }

    /// Length of the part's vector, `[x_1..x_n, y_1..y_n]`.
    pub fn d(&self) -> usize {
        2 * self.indices.len()
    }

    /// Radius values per row (levels × n; 0 without radii).
    pub fn radius_width(&self) -> usize {
        self.radius_levels.len() * self.indices.len()
    }

    /// Values per row of the model's `features` input (CONTRACT section 5): values·mask (d),
    /// mask (d), then the box row ([`BOX_WIDTH`]) for a model that reads it.
    pub fn in_width(&self) -> usize {
        2 * self.d() + if self.box_input { BOX_WIDTH } else { 0 }
    }

    /// Values per row of the model's `estimate` output: the point estimate (d), then the
    /// radii (levels × n) when present.
    pub fn out_width(&self) -> usize {
        self.d() + self.radius_width()
    }
}

/// Values of the box row that ends a part's `features` when its model reads the box (CONTRACT
/// section 5): the two corners in the part's normalized space and the presence flag.
pub const BOX_WIDTH: usize = 5;

/// The box row of one pose for one part (CONTRACT section 5): the person box
/// `[x_min, y_min, x_max, y_max]` (image pixels) has its two corners (x_min, y_min) and
/// (x_max, y_max) go through exactly the keypoints' forward transform of the part (rotation
/// about the frame's centre, then `(r − origin) / k`), giving
/// `[x_min', y_min', x_max', y_max', 1]`; without a box `[0, 0, 0, 0, 0]`. Meaningful for a
/// part with status `imputed` (the only one the model sees).
pub fn box_row(bbox: Option<[f64; 4]>, frame: &Frame) -> [f64; BOX_WIDTH] {
    let Some([x_min, y_min, x_max, y_max]) = bbox else {
        return [0.0; BOX_WIDTH];
    };
    let (sin, cos) = frame.theta.sin_cos();
    let k = frame.scale;
    let [ax, ay] = rotate([x_min, y_min], cos, sin, frame.centre);
    let [bx, by] = rotate([x_max, y_max], cos, sin, frame.centre);
    [
        (ax - frame.origin[0]) / k,
        (ay - frame.origin[1]) / k,
        (bx - frame.origin[0]) / k,
        (by - frame.origin[1]) / k,
        1.0,
    ]
}

/// A part name for the life of the process: part names come from the manifest but are labels
/// of metrics and keys of answers everywhere. Each distinct name is leaked once (a few bytes),
/// however often a manifest is read.
pub fn intern(name: &str) -> &'static str {
    use std::{collections::HashSet, sync::Mutex};
    static NAMES: Mutex<Option<HashSet<&'static str>>> = Mutex::new(None);
    let mut guard = NAMES.lock().unwrap_or_else(|p| p.into_inner());
    let set = guard.get_or_insert_with(HashSet::new);
    if let Some(known) = set.get(name) {
        return known;
    }
    let leaked: &'static str = Box::leak(name.to_owned().into_boxed_str());
    set.insert(leaked);
    leaked
}

/// What happened to a part (CONTRACT section 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Some keypoints missing, enough observed: the model completes it.
    Imputed,
    /// Nothing missing: the model is not run.
    Complete,
    /// Fewer than `min_observed` keypoints observed: missing ones stay missing.
    TooFewObserved,
    /// Observed extent below `min_extent_px`: missing ones stay missing.
    #[serde(rename = "degenerate_extent")]
    Degenerate,
}

impl Status {
    /// The name used in JSON, metrics and fixtures.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Imputed => "imputed",
            Status::Complete => "complete",
            Status::TooFewObserved => "too_few_observed",
            Status::Degenerate => "degenerate_extent",
        }
    }

    /// Every status, for metric pre-registration.
    pub const ALL: [Status; 4] = [
        Status::Imputed,
        Status::Complete,
        Status::TooFewObserved,
        Status::Degenerate,
    ];
}

/// The per-pose quantities that the inverse needs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Rotation angle in radians, in (−π/2, π/2]; 0 when an anchor is missing.
    pub theta: f64,
    /// Rotation centre (the centre anchor); (0, 0) when an anchor is missing.
    pub centre: [f64; 2],
    /// Normalization origin per axis, in rotated pixels.
    pub origin: [f64; 2],
    /// Isotropic normalization scale k (rotated pixels per unit), the same for both axes.
    pub scale: f64,
    /// The part's status.
    pub status: Status,
}

/// Forward transform of one part of one pose.
#[derive(Clone, Copy, Debug)]
pub struct Forward {
    /// Frame for the inverse.
    pub frame: Frame,
    /// `d` = 2n, the length of the vectors below.
    pub d: usize,
    /// Rotated, reduced vector `[x'_1..x'_n, y'_1..y'_n]`, 0 at missing entries.
    pub rotated: [f64; MAX_D],
    /// 1 observed, 0 missing, same layout.
    pub mask: [f64; MAX_D],
    /// Normalized vector, 0 at missing entries.
    pub normalized: [f64; MAX_D],
}

impl Forward {
    /// The meaningful part of `rotated`.
    pub fn rotated(&self) -> &[f64] {
        &self.rotated[..self.d]
    }
    /// The meaningful part of `mask`.
    pub fn mask(&self) -> &[f64] {
        &self.mask[..self.d]
    }
    /// The meaningful part of `normalized`.
    pub fn normalized(&self) -> &[f64] {
        &self.normalized[..self.d]
    }
}

/// Rotation angle and centre (CONTRACT 3.1): θ = arctan(dy/dx) folded onto (−π/2, π/2], so a
/// person seen from behind stays upright; θ = 0, centre (0, 0) without both distinct anchors,
/// and for a part that is not rotated.
pub fn rotation(pose: &CanonicalPose, spec: &PartSpec) -> (f64, [f64; 2]) {
    let r = spec.indices[spec.anchors.0];
    let l = spec.indices[spec.anchors.1];
    if !(spec.rotate && pose.observed[r] && pose.observed[l]) {
        return (0.0, [0.0, 0.0]);
    }
    let dx = pose.xy[l][0] - pose.xy[r][0];
    let dy = pose.xy[l][1] - pose.xy[r][1];
    if dx == 0.0 && dy == 0.0 {
        return (0.0, [0.0, 0.0]);
    }
    let mut theta = dy.atan2(dx);
    // The same two folds, in the same order, as the trainer.
    if theta > std::f64::consts::FRAC_PI_2 {
        theta -= std::f64::consts::PI;
    }
    if theta <= -std::f64::consts::FRAC_PI_2 {
        theta += std::f64::consts::PI;
    }
    (theta, pose.xy[r])
}

/// Rotates a point by −θ about `centre`; the result is relative to the centre (CONTRACT 3.2).
#[inline]
pub fn rotate(p: [f64; 2], cos: f64, sin: f64, centre: [f64; 2]) -> [f64; 2] {
    let px = p[0] - centre[0];
    let py = p[1] - centre[1];
    [cos * px + sin * py, -sin * px + cos * py]
}

/// Inverse of [`rotate`] (CONTRACT 6).
#[inline]
pub fn unrotate(r: [f64; 2], cos: f64, sin: f64, centre: [f64; 2]) -> [f64; 2] {
    [
        centre[0] + cos * r[0] - sin * r[1],
        centre[1] + sin * r[0] + cos * r[1],
    ]
}

/// Separation, rotation, reduction and observed-keypoint normalization of one part
/// (CONTRACT sections 2-4).
pub fn forward(pose: &CanonicalPose, spec: &PartSpec) -> Forward {
    let n = spec.n();
    let d = 2 * n;
    let (theta, centre) = rotation(pose, spec);
    let (sin, cos) = theta.sin_cos();
    let mut rotated = [0.0; MAX_D];
    let mut mask = [0.0; MAX_D];
    let mut count = 0usize;
    let (mut lo_x, mut lo_y) = (f64::INFINITY, f64::INFINITY);
    let (mut hi_x, mut hi_y) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    for (j, &k) in spec.indices.iter().enumerate() {
        if !pose.observed[k] {
            continue;
        }
        let [x, y] = rotate(pose.xy[k], cos, sin, centre);
        rotated[j] = x;
        rotated[n + j] = y;
        mask[j] = 1.0;
        mask[n + j] = 1.0;
        count += 1;
        lo_x = lo_x.min(x);
        hi_x = hi_x.max(x);
        lo_y = lo_y.min(y);
        hi_y = hi_y.max(y);
    }
    let extent = (hi_x - lo_x).max(hi_y - lo_y);
    // Precedence as in the trainer: too few observed, then degenerate, then complete.
    // `!(extent >= min)` as in the trainer's `~(extent >= min)`: a NaN extent is degenerate.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    let status = if count < spec.min_observed {
        Status::TooFewObserved
    } else if !(extent >= spec.min_extent_px) {
        Status::Degenerate
    } else if count == n {
        Status::Complete
    } else {
        Status::Imputed
    };
    let usable = matches!(status, Status::Imputed | Status::Complete);
    let k = if usable { spec.span * extent } else { 1.0 };
    let mid = if usable {
        [0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y)]
    } else {
        [0.0, 0.0]
    };
    let origin = [mid[0] - 0.5 * k, mid[1] - 0.5 * k];
    let mut normalized = [0.0; MAX_D];
    for j in 0..n {
        if mask[j] != 0.0 {
            normalized[j] = (rotated[j] - origin[0]) / k;
            normalized[n + j] = (rotated[n + j] - origin[1]) / k;
        }
    }
    Forward {
        frame: Frame {
            theta,
            centre,
            origin,
            scale: k,
            status,
        },
        d,
        rotated,
        mask,
        normalized,
    }
}

/// Most radius levels a part may declare.
pub const MAX_LEVELS: usize = 4;

/// The pixel radii of one imputed keypoint, one per level of [`PartSpec::radius_levels`].
pub type Radii = [f64; MAX_LEVELS];

/// Where the model's outputs for one part of one pose go: the pose's positions, flags and
/// radii, all in OpenPose-18 order (the caller starts from "nothing imputed").
pub struct Merged<'a> {
    /// Pixel position of every keypoint the model filled.
    pub completed: &'a mut [[f64; 2]; OP18_LEN],
    /// True where the model filled the keypoint.
    pub imputed: &'a mut [bool; OP18_LEN],
    /// The radii of every filled keypoint, for a part with radius levels.
    pub radii: &'a mut [Option<Radii>; OP18_LEN],
}

/// Inverse and merge (CONTRACT 6) for a part with status `Imputed`: every missing keypoint of
/// the part gets the model's position and, for a part with radii (`log_radius`, the L·n
/// columns of `estimate` after the point estimate), its radii in pixels,
/// `exp(log_radius[l·n + j]) · k`: the exp of only the radii an answer uses. A keypoint whose
/// position or any radius is not a finite number stays missing: the model cannot stand behind
/// it. Returns how many did. Observed keypoints are not touched (the caller copies them from
/// the request).
pub fn inverse_into(
    pose: &CanonicalPose,
    spec: &PartSpec,
    frame: &Frame,
    model_output: &[f32],
    log_radius: &[f32],
    out: Merged<'_>,
) -> u64 {
    if frame.status != Status::Imputed {
        return 0;
    }
    let n = spec.n();
    let levels = spec.radius_levels.len();
    let (sin, cos) = frame.theta.sin_cos();
    let k = frame.scale;
    let mut left = 0;
    'keypoints: for (j, &idx) in spec.indices.iter().enumerate() {
        if pose.observed[idx] {
            continue;
        }
        let (ox, oy) = (model_output[j], model_output[n + j]);
        if !(ox.is_finite() && oy.is_finite()) {
            left += 1;
            continue;
        }
        let mut r = [0.0; MAX_LEVELS];
        for (l, slot) in r.iter_mut().enumerate().take(levels) {
            // A radius the output lacks is as unusable as a non-finite one.
            let v = log_radius
                .get(l * n + j)
                .map_or(f64::NAN, |&r| f64::from(r).exp() * k);
            if !v.is_finite() {
                left += 1;
                continue 'keypoints;
            }
            *slot = v;
        }
        let xr = f64::from(ox) * k + frame.origin[0];
        let yr = f64::from(oy) * k + frame.origin[1];
        out.completed[idx] = unrotate([xr, yr], cos, sin, frame.centre);
        out.imputed[idx] = true;
        if levels > 0 {
            out.radii[idx] = Some(r);
        }
    }
    left
}

/// Maps a normalized vector back to image pixels for every keypoint of the part (the
/// trainer's `inverse`); used by tests for round trips.
pub fn inverse_all(spec: &PartSpec, frame: &Frame, values: &[f64]) -> Vec<[f64; 2]> {
    let n = spec.n();
    let (sin, cos) = frame.theta.sin_cos();
    (0..n)
        .map(|j| {
            let xr = values[j] * frame.scale + frame.origin[0];
            let yr = values[n + j] * frame.scale + frame.origin[1];
            unrotate([xr, yr], cos, sin, frame.centre)
        })
        .collect()
}

/// The default model's one part (CONTRACT section 2): every keypoint, in the image's axes (not
/// rotated; the shoulders are its anchors all the same), span 1 (linear output), at least 3
/// observed, radii at 50 % and 90 %.
pub fn whole_pose_part() -> PartSpec {
    PartSpec {
        name: "pose",
        indices: (0..OP18_LEN).collect(),
        anchors: (2, 5),
        rotate: false,
        span: 1.0,
        min_observed: 3,
        min_extent_px: 1.0,
        radius_levels: vec![0.5, 0.9],
        box_input: false,
    }
}

/// The paper model's two parts (CONTRACT section 2) with its defaults.
pub fn contract_parts() -> Vec<PartSpec> {
    vec![
        PartSpec {
            name: "head",
            indices: vec![0, 14, 15, 16, 17],
            anchors: (3, 4),
            rotate: true,
            span: 6.0,
            min_observed: 2,
            min_extent_px: 1.0,
            radius_levels: Vec::new(),
            box_input: false,
        },
        PartSpec {
            name: "body",
            indices: (1..=13).collect(),
            anchors: (1, 4),
            rotate: true,
            span: 6.0,
            min_observed: 3,
            min_extent_px: 1.0,
            radius_levels: Vec::new(),
            box_input: false,
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_from(points: &[(usize, f64, f64)]) -> CanonicalPose {
        let mut p = CanonicalPose {
            xy: [[0.0; 2]; OP18_LEN],
            observed: [false; OP18_LEN],
        };
        for &(i, x, y) in points {
            p.xy[i] = [x, y];
            p.observed[i] = true;
        }
        p
    }

    /// The neck, shoulders and hips observed; the rest missing.
    fn torso() -> CanonicalPose {
        pose_from(&[
            (1, 100.0, 50.0),
            (2, 80.0, 52.0),
            (5, 121.0, 47.0),
            (8, 90.0, 150.0),
            (11, 110.0, 151.0),
        ])
    }

    #[test]
    fn angle_is_acute_and_back_facing_stays_upright() {
        let head = &contract_parts()[0];
        // l_ear to the right of r_ear, level: θ = 0.
        let p = pose_from(&[(16, 10.0, 5.0), (17, 20.0, 5.0)]);
        assert_eq!(rotation(&p, head), (0.0, [10.0, 5.0]));
        // Seen from behind: l_ear to the left; atan2 gives π, folded to 0.
        let p = pose_from(&[(16, 20.0, 5.0), (17, 10.0, 5.0)]);
        assert_eq!(rotation(&p, head).0, 0.0);
        // Vertical: θ = π/2 both ways.
        let p = pose_from(&[(16, 10.0, 5.0), (17, 10.0, 9.0)]);
        assert_eq!(rotation(&p, head).0, std::f64::consts::FRAC_PI_2);
        let p = pose_from(&[(16, 10.0, 9.0), (17, 10.0, 5.0)]);
        assert_eq!(rotation(&p, head).0, std::f64::consts::FRAC_PI_2);
        // Coincident anchors or a missing one: no rotation, centre 0.
        let p = pose_from(&[(16, 10.0, 5.0), (17, 10.0, 5.0)]);
        assert_eq!(rotation(&p, head), (0.0, [0.0, 0.0]));
        let p = pose_from(&[(16, 10.0, 5.0)]);
        assert_eq!(rotation(&p, head), (0.0, [0.0, 0.0]));
        // A part that is not rotated: never, whatever its anchors.
        let unrotated = PartSpec {
            rotate: false,
            ..head.clone()
        };
        let p = pose_from(&[(16, 10.0, 5.0), (17, 10.0, 9.0)]);
        assert_eq!(rotation(&p, &unrotated), (0.0, [0.0, 0.0]));
    }

    #[test]
    fn statuses() {
        let head = &contract_parts()[0];
        let all = pose_from(&[
            (0, 15.0, 10.0),
            (14, 13.0, 8.0),
            (15, 17.0, 8.0),
            (16, 10.0, 9.0),
            (17, 20.0, 9.0),
        ]);
        assert_eq!(forward(&all, head).frame.status, Status::Complete);
        let one = pose_from(&[(0, 15.0, 10.0)]);
        assert_eq!(forward(&one, head).frame.status, Status::TooFewObserved);
        let tiny = pose_from(&[(0, 15.0, 10.0), (14, 15.5, 10.5)]);
        assert_eq!(forward(&tiny, head).frame.status, Status::Degenerate);
        let ok = pose_from(&[(0, 15.0, 10.0), (14, 13.0, 8.0), (16, 10.0, 9.0)]);
        let f = forward(&ok, head);
        assert_eq!(f.frame.status, Status::Imputed);
        // Isotropic scale span × extent, observed box centred in [0, 1].
        assert!(f.frame.scale > 0.0);
        let xs: Vec<f64> = (0..5)
            .filter(|&j| f.mask[j] == 1.0)
            .map(|j| f.normalized[j])
            .collect();
        let lo = xs.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert!((0.5 * (lo + hi) - 0.5).abs() < 1e-12);
        // Missing entries are 0 in every vector.
        assert_eq!(f.normalized[2], 0.0);
        assert_eq!(f.rotated[2], 0.0);
        assert_eq!(f.mask[2], 0.0);
    }

    #[test]
    fn complete_but_degenerate_is_degenerate() {
        // The trainer gives degenerate precedence over complete.
        let head = &contract_parts()[0];
        let p = pose_from(&[
            (0, 5.0, 5.0),
            (14, 5.0, 5.0),
            (15, 5.0, 5.0),
            (16, 5.0, 5.0),
            (17, 5.0, 5.0),
        ]);
        assert_eq!(forward(&p, head).frame.status, Status::Degenerate);
    }

    #[test]
    fn inverse_of_forward_recovers_observed() {
        let body = &contract_parts()[1];
        let p = torso();
        let f = forward(&p, body);
        assert_eq!(f.frame.status, Status::Imputed);
        let back = inverse_all(body, &f.frame, f.normalized());
        for (j, &idx) in body.indices.iter().enumerate() {
            if p.observed[idx] {
                assert!((back[j][0] - p.xy[idx][0]).abs() < 1e-9);
                assert!((back[j][1] - p.xy[idx][1]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn a_keypoint_without_a_finite_answer_stays_missing() {
        let spec = whole_pose_part();
        let (n, d) = (spec.n(), spec.d());
        let p = torso();
        let f = forward(&p, &spec);
        assert_eq!(f.frame.status, Status::Imputed);
        let merge = |point: &[f32], radius: &[f32]| {
            let (mut completed, mut imputed, mut radii) =
                ([[0.0; 2]; OP18_LEN], [false; OP18_LEN], [None; OP18_LEN]);
            let merged = Merged {
                completed: &mut completed,
                imputed: &mut imputed,
                radii: &mut radii,
            };
            let left = inverse_into(&p, &spec, &f.frame, point, radius, merged);
            (left, completed, imputed, radii)
        };
        let mut point = vec![0.5f32; d];
        let mut radius = vec![0.1f32.ln(); 2 * n]; // log radii, as the model gives them
        point[n] = f32::NAN; // nose: y not finite
        point[3] = f32::INFINITY; // r_elbow: x not finite
        radius[n + 4] = f32::NAN; // r_wrist: its 90 % radius not finite
        radius[6] = 800.0; // l_elbow: a 50 % radius whose exp is not finite
        let (left, completed, imputed, radii) = merge(&point, &radius);
        assert_eq!(left, 4);
        for k in 0..OP18_LEN {
            let answered = !p.observed[k] && ![0, 3, 4, 6].contains(&k);
            assert_eq!(imputed[k], answered, "keypoint {k}");
            assert_eq!(radii[k].is_some(), answered, "keypoint {k}");
            if !answered {
                assert_eq!(completed[k], [0.0, 0.0], "keypoint {k} untouched");
            }
        }
        let r = radii[7].expect("l_wrist answered");
        assert!(r[0] == f64::from(0.1f32.ln()).exp() * f.frame.scale && r[0] == r[1]);
        assert!((r[0] / f.frame.scale - 0.1).abs() < 1e-7);
        // Too few radii for the declared levels: nothing is answered.
        let (left, _, imputed, _) = merge(&point, &[]);
        assert_eq!(left, p.observed.iter().filter(|o| !**o).count() as u64);
        assert!(!imputed.iter().any(|i| *i));
    }

    #[test]
    fn box_row_without_a_box_is_zeros() {
        let body = &contract_parts()[1];
        let p = pose_from(&[(1, 100.0, 50.0), (2, 80.0, 52.0), (5, 121.0, 47.0)]);
        let f = forward(&p, body);
        assert_eq!(box_row(None, &f.frame), [0.0; BOX_WIDTH]);
    }

    #[test]
    fn box_row_in_an_unrotated_frame_is_the_normalized_corners() {
        let frame = Frame {
            theta: 0.0,
            centre: [0.0, 0.0],
            origin: [10.0, 20.0],
            scale: 4.0,
            status: Status::Imputed,
        };
        assert_eq!(
            box_row(Some([14.0, 22.0, 30.0, 60.0]), &frame),
            [1.0, 0.5, 5.0, 10.0, 1.0]
        );
        // the identity frame: pixels as they are, and the presence flag
        let identity = Frame {
            origin: [0.0, 0.0],
            scale: 1.0,
            ..frame
        };
        assert_eq!(
            box_row(Some([1.5, 2.5, 3.5, 4.5]), &identity),
            [1.5, 2.5, 3.5, 4.5, 1.0]
        );
    }

    #[test]
    fn box_corners_go_through_the_keypoints_transform() {
        // A rotated part (the head, tilted ears): a corner placed on an observed keypoint
        // lands exactly on that keypoint's normalized value, bit for bit.
        let head = &contract_parts()[0];
        let p = pose_from(&[(0, 15.0, 10.0), (16, 10.0, 9.0), (17, 20.0, 13.0)]);
        let f = forward(&p, head);
        assert_eq!(f.frame.status, Status::Imputed);
        assert!(f.frame.theta != 0.0);
        let (n, nose, l_ear) = (head.n(), 0, 4);
        let row = box_row(Some([15.0, 10.0, 20.0, 13.0]), &f.frame);
        assert_eq!(
            row,
            [
                f.normalized[nose],
                f.normalized[n + nose],
                f.normalized[l_ear],
                f.normalized[n + l_ear],
                1.0
            ]
        );
        // and the corners rotate like keypoints: the box's diagonal keeps its length (in
        // units of k) but not its direction
        let diag = |r: &[f64]| (r[2] - r[0]).hypot(r[3] - r[1]);
        let want = (5.0f64).hypot(3.0) / f.frame.scale;
        assert!((diag(&row) - want).abs() < 1e-12, "{row:?}");
        let unrotated = box_row(
            Some([15.0, 10.0, 20.0, 13.0]),
            &Frame {
                theta: 0.0,
                ..f.frame
            },
        );
        assert!((row[3] - row[1] - (unrotated[3] - unrotated[1])).abs() > 1e-3);
        // the inverse of a row's corners gives the box back
        let back = inverse_all(
            &PartSpec {
                indices: vec![0, 14],
                anchors: (0, 1),
                ..head.clone()
            },
            &f.frame,
            &[row[0], row[2], row[1], row[3]],
        );
        for (got, want) in back.iter().zip([[15.0, 10.0], [20.0, 13.0]]) {
            assert!((got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1e-9);
        }
    }
}
