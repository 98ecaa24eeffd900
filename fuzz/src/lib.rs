//! Shared pieces of sdr-gain's fuzz targets (see `fuzz/README.md`):
//!
//! - [`Reader`]: decodes the numbers a fuzzer should try from raw bytes (NaN, ±inf, huge,
//!   negative, subnormal, just past the 1e6 limit, ordinary pixels).
//! - [`shipped_specs`]: the part constants of the shipped model, read through the service's own
//!   manifest parser.
//! - [`check_pipeline`]: runs a request through the per-pose pipeline of the inference core
//!   (layout → OpenPose-18 → forward transform per part → model output → inverse and merge →
//!   the request's layout) and asserts its invariants. `Core::preprocess` and
//!   `Core::postprocess` need a loaded ONNX model and a batcher, so this calls the same public
//!   steps (`layout::to_openpose18`, `transforms::forward`, `transforms::inverse_into`,
//!   `layout::from_openpose18`) in the same order, with the model replaced by the caller.

use std::{
    f64::consts::FRAC_PI_2,
    path::Path,
    sync::{Arc, OnceLock},
};

use sdr_gain::{
    core::{CompleteRequest, CompleteResponse, CompletedPose, Parts},
    layout::{self, COCO17, Keypoint, Layout, OP18_LEN, OPENPOSE18},
    manifest::{Manifest, RawManifest},
    transforms::{self, PartSpec, Status},
};

/// The shipped model's manifest, as the service reads it.
pub const SHIPPED_MANIFEST: &str = include_str!("../../models/sdr-gain-coco/manifest.json");

/// Most poses per request, the service's default (`--max-poses-per-request`).
pub const MAX_POSES: usize = 1024;

/// The shipped manifest before validation (for targets that vary its numbers).
pub fn shipped_raw_manifest() -> &'static RawManifest {
    static RAW: OnceLock<RawManifest> = OnceLock::new();
    RAW.get_or_init(|| serde_json::from_str(SHIPPED_MANIFEST).expect("shipped manifest parses"))
}

/// Validates a manifest with the service's rules (model directory `models/fuzz`).
pub fn validate_manifest(raw: RawManifest) -> Option<Vec<PartSpec>> {
    let dir = Path::new("models/fuzz");
    Manifest::validate(raw, dir, &dir.join("manifest.json"))
        .ok()
        .map(|m| m.parts.into_iter().map(|p| p.spec).collect())
}

/// Part constants of the shipped model (head, body), through the service's manifest parser.
pub fn shipped_specs() -> &'static [PartSpec] {
    static SPECS: OnceLock<Vec<PartSpec>> = OnceLock::new();
    SPECS.get_or_init(|| {
        let dir = Path::new("models/sdr-gain-coco");
        Manifest::parse(SHIPPED_MANIFEST, dir, &dir.join("manifest.json"))
            .expect("the shipped manifest is valid")
            .parts
            .into_iter()
            .map(|p| p.spec)
            .collect()
    })
}

/// Numbers worth trying at every numeric input.
pub const SPECIAL: [f64; 24] = [
    f64::NAN,
    -f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    0.0,
    -0.0,
    1e6,
    1e6 + 1.1641532182693481e-10, // the next double after 1e6
    -5e-324,
    5e-324,
    f64::MIN_POSITIVE,
    f64::MAX,
    f64::MIN,
    f64::EPSILON,
    1e-300,
    1e300,
    0.5,
    1.0,
    1.0 + f64::EPSILON,
    0.1,
    999_999.999_999,
    6.0,
    -1.0,
    65_536.0,
];

/// Reads fuzz input front to back; past the end every byte is 0 (so short inputs still make
/// whole requests).
pub struct Reader<'a> {
    data: &'a [u8],
}

impl<'a> Reader<'a> {
    /// A reader over `data`.
    pub fn new(data: &'a [u8]) -> Self {
        Reader { data }
    }

    /// Fixed-size little-endian chunk, zero-padded.
    pub fn bytes<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        let n = N.min(self.data.len());
        out[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        out
    }

    /// One byte.
    pub fn u8(&mut self) -> u8 {
        self.bytes::<1>()[0]
    }

    /// Two bytes, little-endian.
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.bytes())
    }

    /// A number: a tag byte, then its payload.
    ///
    /// | tag % 6 | value | payload |
    /// |---|---|---|
    /// | 0 | any f64 (bit pattern) | 8 bytes LE |
    /// | 1 | whole pixel 0..=65535 | 2 bytes LE |
    /// | 2 | fractional 0..≈4.2e6 (crosses the 1e6 limit) | 4 bytes LE, / 1024 |
    /// | 3 | [`SPECIAL`] | 1 byte |
    /// | 4 | negative pixel −65535..=0 | 2 bytes LE |
    /// | 5 | confidence-like 0..=1 | 1 byte, / 255 |
    pub fn value(&mut self) -> f64 {
        match self.u8() % 6 {
            0 => f64::from_le_bytes(self.bytes()),
            1 => f64::from(self.u16()),
            2 => f64::from(u32::from_le_bytes(self.bytes())) / 1024.0,
            3 => SPECIAL[usize::from(self.u8()) % SPECIAL.len()],
            4 => -f64::from(self.u16()),
            _ => f64::from(self.u8()) / 255.0,
        }
    }
}

/// Encoders for [`Reader`]'s format (the seed generator uses them).
pub mod encode {
    /// A number exactly (tag 0 + 8 bytes).
    pub fn value(out: &mut Vec<u8>, v: f64) {
        out.push(0);
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// A cheap deterministic stand-in for the model: values in [0, 1], with exact 0 and 1 now and
/// then, seeded by the input.
pub struct FakeModel(u64);

impl FakeModel {
    /// Seeded by `data` (FNV-1a).
    pub fn from_input(data: &[u8]) -> Self {
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for &b in data.iter().take(256) {
            h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
        FakeModel(h | 1)
    }

    /// Next output in [0, 1].
    pub fn output(&mut self) -> f32 {
        // xorshift64
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        match self.0 % 64 {
            0 => 0.0,
            1 => 1.0,
            r => (r as f32) / 63.0,
        }
    }
}

fn bits(k: &Keypoint) -> Option<[u64; 3]> {
    k.map(|v| v.map(f64::to_bits))
}

/// COCO-17 index of a keypoint name.
fn coco17_index(name: &str) -> usize {
    COCO17
        .iter()
        .position(|n| *n == name)
        .expect("a COCO-17 name")
}

/// Runs every pose of `req` through the core's per-pose pipeline (see the crate docs) with
/// the part constants `specs`, `model(part, entry)` standing in for the ONNX output, and
/// checks:
///
/// - the canonical pose follows CONTRACT 1 (observed rule, COCO-17 neck, bits kept);
/// - statuses follow CONTRACT 4's precedence, masks and missing entries are as specified;
/// - inverse and merge only ever write the part's missing keypoints, each exactly when the
///   model gave finite values for it; observed keypoints come back bit for bit as sent, and
///   an imputed keypoint carries the confidence that was sent (0 for null);
/// - when `valid` (the request passed `core::validate`): finite angles in (−π/2, π/2],
///   positive finite scales, finite float32 model inputs with observed entries in [0, 1], the
///   round trip forward∘inverse gives the observed keypoints back within rounding, every
///   missing keypoint of an `imputed` part is filled with finite values, and forward of an
///   imputed keypoint gives the model's output back.
///
/// Every pose must have `req.layout.len()` keypoints (`validate` guarantees it; the
/// conversion's documented precondition). Returns the completed poses.
pub fn check_pipeline(
    req: &CompleteRequest,
    specs: &[PartSpec],
    valid: bool,
    model: &mut dyn FnMut(usize, usize) -> f32,
) -> Vec<CompletedPose> {
    let layout = req.layout;
    let mc = req.min_confidence;
    let mut poses = Vec::with_capacity(req.poses.len());
    for pose in &req.poses {
        let sent = &pose.keypoints;
        assert_eq!(sent.len(), layout.len(), "precondition: validated length");
        let c = layout::to_openpose18(layout, sent, mc);

        // CONTRACT 1: the canonical pose.
        for (i, src) in layout.source().iter().enumerate() {
            match src {
                Some(s) => {
                    let obs = layout::is_observed(&sent[*s], mc);
                    assert_eq!(c.observed[i], obs, "observed rule, {}", OPENPOSE18[i]);
                    if let (true, Some([x, y, _])) = (obs, sent[*s]) {
                        assert_eq!(c.xy[i].map(f64::to_bits), [x.to_bits(), y.to_bits()]);
                    }
                }
                None => {
                    assert_eq!(layout, Layout::Coco17, "only COCO-17 derives a keypoint");
                    let r = &sent[coco17_index("r_shoulder")];
                    let l = &sent[coco17_index("l_shoulder")];
                    let both = layout::is_observed(r, mc) && layout::is_observed(l, mc);
                    assert_eq!(c.observed[i], both, "COCO-17 neck needs both shoulders");
                }
            }
        }

        let mut completed = [[0.0f64; 2]; OP18_LEN];
        let mut imputed = [false; OP18_LEN];
        let mut parts = Vec::with_capacity(specs.len());
        for (p, spec) in specs.iter().enumerate() {
            let f = transforms::forward(&c, spec);
            let n = spec.n();
            assert_eq!(f.d, 2 * n);
            let count = spec.indices.iter().filter(|&&k| c.observed[k]).count();
            for (j, &k) in spec.indices.iter().enumerate() {
                let m = if c.observed[k] { 1.0 } else { 0.0 };
                assert_eq!(
                    (f.mask[j], f.mask[n + j]),
                    (m, m),
                    "mask of {}",
                    OPENPOSE18[k]
                );
                if !c.observed[k] {
                    assert_eq!([f.rotated[j], f.rotated[n + j]], [0.0, 0.0]);
                    assert_eq!([f.normalized[j], f.normalized[n + j]], [0.0, 0.0]);
                }
            }
            let status = f.frame.status;
            match status {
                Status::TooFewObserved => assert!(count < spec.min_observed),
                Status::Degenerate => assert!(count >= spec.min_observed),
                Status::Complete => assert!(count == n && count >= spec.min_observed),
                Status::Imputed => assert!(count >= spec.min_observed && count < n),
            }
            let usable = matches!(status, Status::Imputed | Status::Complete);
            let (sin, cos) = f.frame.theta.sin_cos();
            if valid {
                let theta = f.frame.theta;
                assert!(
                    theta.is_finite() && theta > -FRAC_PI_2 && theta <= FRAC_PI_2,
                    "theta {theta}"
                );
                if usable {
                    let k = f.frame.scale;
                    assert!(k.is_finite() && k > 0.0, "{} scale {k}", spec.name);
                    assert!(f.frame.origin.iter().all(|o| o.is_finite()));
                    for (j, &kp) in spec.indices.iter().enumerate() {
                        if !c.observed[kp] {
                            continue;
                        }
                        for v in [f.normalized[j], f.normalized[n + j]] {
                            assert!((v as f32).is_finite(), "model input {v}");
                            assert!((-1e-9..=1.0 + 1e-9).contains(&v), "observed entry {v}");
                        }
                    }
                    // The box row (CONTRACT 5): zeros without a box; with a valid one its
                    // corners are finite at the float32 boundary, its flag 1.
                    let row = transforms::box_row(pose.bbox, &f.frame);
                    match pose.bbox {
                        None => assert_eq!(row, [0.0; transforms::BOX_WIDTH]),
                        Some(_) => {
                            assert!(row.iter().all(|v| (*v as f32).is_finite()), "box {row:?}");
                            assert_eq!(row[4], 1.0);
                        }
                    }
                    // Round trip: forward then inverse gives the observed keypoints back.
                    let back = transforms::inverse_all(spec, &f.frame, f.normalized());
                    let [cx, cy] = f.frame.centre;
                    for (j, &kp) in spec.indices.iter().enumerate() {
                        if !c.observed[kp] {
                            continue;
                        }
                        let [x, y] = c.xy[kp];
                        let tol = 1e-12 * (1.0 + k + cx.abs() + cy.abs() + x.abs() + y.abs());
                        assert!(
                            (back[j][0] - x).abs() <= tol && (back[j][1] - y).abs() <= tol,
                            "{} round trip of {}: {:?} -> {:?} (tolerance {tol})",
                            spec.name,
                            OPENPOSE18[kp],
                            [x, y],
                            back[j]
                        );
                    }
                }
            }

            if status == Status::Imputed {
                let out: Vec<f32> = (0..spec.out_width()).map(|e| model(p, e)).collect();
                let (out, log_radius) = out.split_at(f.d);
                let levels = spec.radius_levels.len();
                let (before_xy, before_flags) = (completed, imputed);
                let mut radii = [None; OP18_LEN];
                let merged = transforms::Merged {
                    completed: &mut completed,
                    imputed: &mut imputed,
                    radii: &mut radii,
                };
                let left = transforms::inverse_into(&c, spec, &f.frame, out, log_radius, merged);
                let mut unanswerable = 0;
                for i in 0..OP18_LEN {
                    let target = spec.indices.contains(&i) && !c.observed[i];
                    if !target {
                        assert_eq!(imputed[i], before_flags[i], "{} touched", OPENPOSE18[i]);
                        assert_eq!(
                            completed[i].map(f64::to_bits),
                            before_xy[i].map(f64::to_bits),
                            "{} touched",
                            OPENPOSE18[i]
                        );
                    }
                }
                for (j, &kp) in spec.indices.iter().enumerate() {
                    if c.observed[kp] {
                        continue;
                    }
                    // CONTRACT 6: filled iff its position and every radius (the exp of the
                    // model's log radius, in pixels) are finite; the rest stay missing and are
                    // counted.
                    let k = f.frame.scale;
                    let finite = out[j].is_finite()
                        && out[n + j].is_finite()
                        && (0..levels).all(|l| {
                            let r = f64::from(log_radius[l * n + j]).exp() * k;
                            r.is_finite()
                        });
                    unanswerable += u64::from(!finite);
                    assert_eq!(imputed[kp], finite, "{} filled iff finite", OPENPOSE18[kp]);
                    assert_eq!(
                        radii[kp].is_some(),
                        finite && levels > 0,
                        "{} radii iff filled",
                        OPENPOSE18[kp]
                    );
                    if valid && finite {
                        let [x, y] = completed[kp];
                        assert!(x.is_finite() && y.is_finite(), "imputed {:?}", [x, y]);
                        // Forward of the imputed point gives the model's output back.
                        let [xr, yr] = transforms::rotate([x, y], cos, sin, f.frame.centre);
                        let (u, v) = ((xr - f.frame.origin[0]) / k, (yr - f.frame.origin[1]) / k);
                        // rounding of x = u·k + origin (rotated about the centre) is relative
                        // to the magnitudes involved, which can dwarf a tiny scale k
                        let big = f.frame.centre[0].abs()
                            + f.frame.centre[1].abs()
                            + f.frame.origin[0].abs()
                            + f.frame.origin[1].abs()
                            + x.abs()
                            + y.abs();
                        let tol = 1e-9 * (1.0 + big / k);
                        assert!(
                            (u - f64::from(out[j])).abs() <= tol
                                && (v - f64::from(out[n + j])).abs() <= tol,
                            "{} inverse of {:?} -> {:?} -> {:?}",
                            spec.name,
                            [out[j], out[n + j]],
                            [x, y],
                            [u, v]
                        );
                    }
                }
                assert_eq!(left, unanswerable, "{}: keypoints left missing", spec.name);
            }
            parts.push((spec.name, status));
        }

        let (keypoints, flags) = layout::from_openpose18(layout, sent, &completed, &imputed);
        assert_eq!(keypoints.len(), sent.len());
        assert_eq!(flags.len(), sent.len());
        for (j, (out, sent_kp)) in keypoints.iter().zip(sent).enumerate() {
            if flags[j] {
                assert!(
                    !layout::is_observed(sent_kp, mc),
                    "observed keypoint {j} imputed"
                );
                let Some([x, y, conf]) = out else {
                    panic!("imputed keypoint {j} is null")
                };
                assert_eq!(conf.to_bits(), sent_kp.map_or(0.0f64, |k| k[2]).to_bits());
                if valid {
                    assert!(x.is_finite() && y.is_finite());
                }
            } else {
                assert_eq!(
                    bits(out),
                    bits(sent_kp),
                    "keypoint {j} not returned as sent"
                );
            }
        }
        let slots = layout
            .source()
            .iter()
            .zip(imputed)
            .filter(|(s, f)| s.is_some() && *f)
            .count();
        assert_eq!(flags.iter().filter(|f| **f).count(), slots);
        poses.push(CompletedPose {
            keypoints,
            imputed: flags,
            parts: Parts(parts),
            radius: None,
        });
    }
    poses
}

/// Wraps completed poses as the response the service would send.
pub fn response(req: &CompleteRequest, poses: Vec<CompletedPose>) -> CompleteResponse {
    CompleteResponse {
        model: Arc::from("sdr-gain-fuzz@0"),
        layout: req.layout,
        radius_levels: None,
        poses,
    }
}
