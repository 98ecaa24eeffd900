//! The model manifest (`models/<name>/manifest.json`, CONTRACT section 7): parsing,
//! validation against the contract, and the sha256 check of the ONNX files.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::{
    error::StartupError,
    layout::{MAX_COORDINATE, OP18_LEN, OPENPOSE18},
    transforms::{BOX_WIDTH, MAX_LEVELS, PartSpec, intern},
};

/// The manifest schema this server reads (3: each part's graph has one `features` input and
/// one `estimate` output, CONTRACT section 5). The graphs of schemas 1 and 2 took values, mask
/// and box as separate inputs and gave the radius as a second output; `python -m sdrgain
/// reexport --model DIR` rewrites such a model with the same weights.
pub const SCHEMA_VERSION: u64 = 3;

/// Largest accepted normalization span. The observed keypoints land in a box 1/span wide at
/// the float32 model input, so a much larger span leaves them no resolution; and a huge one
/// (above ~1e302) makes `span × extent` infinite, so every imputed keypoint became NaN.
pub const MAX_SPAN: f64 = 1000.0;

/// The manifest as written by the trainer (unknown fields are ignored: training, data and
/// evaluation are free-form).
#[derive(Debug, Clone, Deserialize)]
pub struct RawManifest {
    /// Must be [`SCHEMA_VERSION`].
    pub schema_version: u64,
    /// Name, version and creation time.
    pub model: ModelId,
    /// The layout the model works in; must be "openpose18".
    pub layout: String,
    /// Keypoint names in model order (optional; checked when present).
    #[serde(default)]
    pub keypoints: Option<Vec<String>>,
    /// Normalization settings.
    pub normalization: Normalization,
    /// One entry per part.
    pub parts: Vec<RawPart>,
}

/// Model identity.
#[derive(Debug, Clone, Deserialize)]
pub struct ModelId {
    /// Model name, e.g. "sdr-gain-coco".
    pub name: String,
    /// Model version, e.g. "1.0.0".
    pub version: String,
    /// ISO-8601 creation time.
    #[serde(default)]
    pub created: Option<String>,
}

/// Normalization settings.
#[derive(Debug, Clone, Deserialize)]
pub struct Normalization {
    /// Must be "observed" (the served mode).
    pub mode: String,
    /// Fill value the graph uses at missing entries (informational here).
    #[serde(default)]
    pub fill: Option<f64>,
}

/// Manifests before `rotate` existed rotated every part.
fn rotated_by_default() -> bool {
    true
}

/// One part as written in the manifest.
#[derive(Debug, Clone, Deserialize)]
pub struct RawPart {
    /// Part name, unique in the manifest ("pose"; "head", "body").
    pub name: String,
    /// OpenPose-18 indices in vector order.
    pub indices: Vec<usize>,
    /// OpenPose-18 indices of the rotation anchors (centre, other).
    pub anchors: [usize; 2],
    /// Whether the part is rotated about its anchors (absent: true; false: the image's axes).
    #[serde(default = "rotated_by_default")]
    pub rotate: bool,
    /// Normalization span.
    pub span: f64,
    /// Minimum observed keypoints.
    pub min_observed: usize,
    /// Minimum observed extent in pixels.
    pub min_extent_px: f64,
    /// ONNX file name, relative to the model directory.
    pub file: String,
    /// Hex sha256 of the ONNX file.
    pub sha256: String,
    /// Declared input tensors.
    pub inputs: Vec<TensorDecl>,
    /// Declared output tensors.
    pub outputs: Vec<TensorDecl>,
    /// Probabilities of the radius levels (the log radius columns of `estimate`, one block of
    /// n per level).
    #[serde(default)]
    pub radius_levels: Vec<f64>,
}

/// A declared tensor: name, dtype and shape (`null` = dynamic).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TensorDecl {
    /// Tensor name.
    pub name: String,
    /// Element type, "float32".
    pub dtype: String,
    /// Shape; `None` for a dynamic axis.
    pub shape: Vec<Option<i64>>,
}

/// A validated part: its contract constants and its ONNX file.
#[derive(Debug, Clone)]
pub struct Part {
    /// Contract constants used by the transforms.
    pub spec: PartSpec,
    /// Absolute or model-dir-relative path of the ONNX file.
    pub path: PathBuf,
    /// Expected sha256 (lowercase hex).
    pub sha256: String,
}

/// A validated manifest.
#[derive(Debug, Clone)]
pub struct Manifest {
    /// Where it was read from.
    pub path: PathBuf,
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// Creation time, if given.
    pub created: Option<String>,
    /// Parts in manifest order (disjoint keypoint sets).
    pub parts: Vec<Part>,
}

impl Manifest {
    /// `<name>@<version>`, as answered in every response.
    pub fn model_id(&self) -> String {
        format!("{}@{}", self.name, self.version)
    }

    /// Reads and validates `dir/manifest.json` (not the ONNX digests: see [`verify_file`]).
    pub fn load(dir: &Path) -> Result<Manifest, StartupError> {
        let path = dir.join("manifest.json");
        let fail = |reason: String| StartupError::Manifest {
            path: path.clone(),
            reason,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| {
            fail(format!(
                "cannot read it ({e}); is --model-dir / SDR_GAIN_MODEL_DIR right? \
                 The shipped model is models/sdr-gain-coco"
            ))
        })?;
        Manifest::parse(&text, dir, &path)
    }

    /// Parses the text of a manifest and validates it ([`Manifest::validate`]); `dir` is the
    /// model directory and `path` the manifest's path, for messages. [`Manifest::load`] reads
    /// the file and calls this.
    pub fn parse(text: &str, dir: &Path, path: &Path) -> Result<Manifest, StartupError> {
        let raw: RawManifest = serde_json::from_str(text).map_err(|e| StartupError::Manifest {
            path: path.to_path_buf(),
            reason: format!("not a valid manifest: {e}"),
        })?;
        Manifest::validate(raw, dir, path)
    }

    /// Checks a parsed manifest against the contract: the header (`check_header`), then
    /// each part (`validate_part`), which must have a unique name and keypoints no other part has.
    pub fn validate(raw: RawManifest, dir: &Path, path: &Path) -> Result<Manifest, StartupError> {
        let fail = |reason: String| StartupError::Manifest {
            path: path.to_path_buf(),
            reason,
        };
        check_header(&raw).map_err(fail)?;
        if raw.parts.is_empty() {
            return Err(fail("parts must list at least one part".into()));
        }
        let mut parts: Vec<Part> = Vec::with_capacity(raw.parts.len());
        let mut owner: [Option<usize>; OP18_LEN] = [None; OP18_LEN];
        for (i, rp) in raw.parts.iter().enumerate() {
            let at = format!("parts[{i}] ({:?})", rp.name);
            if rp.name.is_empty() {
                return Err(fail(format!("{at}: name must not be empty")));
            }
            if parts.iter().any(|p| p.spec.name == rp.name) {
                return Err(fail(format!("{at}: part listed twice")));
            }
            let part = validate_part(rp, dir).map_err(|e| fail(format!("{at}: {e}")))?;
            if let Some(other) = parts.iter().find(|p| !p.spec.radius_levels.is_empty())
                && !part.spec.radius_levels.is_empty()
                && other.spec.radius_levels != part.spec.radius_levels
            {
                return Err(fail(format!(
                    "{at}: radius_levels {:?} differ from part {:?}'s {:?}; every part with radii \
                     must have the same levels",
                    part.spec.radius_levels, other.spec.name, other.spec.radius_levels
                )));
            }
            for &k in &part.spec.indices {
                if let Some(other) = owner[k] {
                    return Err(fail(format!(
                        "{at}: keypoint {} ({k}) is already in parts[{other}]; parts must be disjoint",
                        OPENPOSE18[k]
                    )));
                }
                owner[k] = Some(i);
            }
            parts.push(part);
        }
        Ok(Manifest {
            path: path.to_path_buf(),
            name: raw.model.name,
            version: raw.model.version,
            created: raw.model.created,
            parts,
        })
    }
}

/// The manifest's own fields: schema version, layout, keypoint names, normalization mode and
/// model identity.
fn check_header(raw: &RawManifest) -> Result<(), String> {
    if raw.schema_version != SCHEMA_VERSION {
        let hint = if matches!(raw.schema_version, 1 | 2) {
            "; its graphs take values and mask (and box) as separate inputs: `cd trainer && \
             python -m sdrgain reexport --model DIR` rewrites them with the same weights"
        } else {
            ""
        };
        return Err(format!(
            "schema_version {} is not supported (this server reads {SCHEMA_VERSION}){hint}",
            raw.schema_version
        ));
    }
    if raw.layout != "openpose18" {
        return Err(format!(
            "layout must be \"openpose18\", got {:?}",
            raw.layout
        ));
    }
    if let Some(names) = &raw.keypoints
        && names
            .iter()
            .map(String::as_str)
            .ne(OPENPOSE18.iter().copied())
    {
        return Err(format!(
            "keypoints must be the OpenPose-18 names in order, got {names:?}"
        ));
    }
    if raw.normalization.mode != "observed" {
        return Err(format!(
            "normalization.mode must be \"observed\" (the served mode), got {:?}",
            raw.normalization.mode
        ));
    }
    if raw.model.name.is_empty() || raw.model.version.is_empty() {
        return Err("model.name and model.version must not be empty".into());
    }
    Ok(())
}

/// One part: keypoints and anchors, the numbers, the file and the tensors.
fn validate_part(rp: &RawPart, dir: &Path) -> Result<Part, String> {
    let anchors = check_keypoints(rp)?;
    check_numbers(rp)?;
    check_file(rp)?;
    let box_input = check_tensors(rp)?;
    Ok(Part {
        spec: PartSpec {
            name: intern(&rp.name),
            indices: rp.indices.clone(),
            anchors,
            rotate: rp.rotate,
            span: rp.span,
            min_observed: rp.min_observed,
            min_extent_px: rp.min_extent_px,
            radius_levels: rp.radius_levels.clone(),
            box_input,
        },
        path: dir.join(&rp.file),
        sha256: rp.sha256.to_ascii_lowercase(),
    })
}

/// The indices are distinct OpenPose-18 keypoints; the anchors two distinct ones of them.
/// Returns the anchors as positions inside the part.
fn check_keypoints(rp: &RawPart) -> Result<(usize, usize), String> {
    if rp.indices.is_empty() {
        return Err("indices must list at least one keypoint".into());
    }
    let mut seen = [false; OP18_LEN];
    for &k in &rp.indices {
        if k >= OP18_LEN {
            return Err(format!(
                "indices must be OpenPose-18 indices (0..{OP18_LEN}), got {k}"
            ));
        }
        if std::mem::replace(&mut seen[k], true) {
            return Err(format!("indices list keypoint {k} twice"));
        }
    }
    let position = |k: usize| rp.indices.iter().position(|&i| i == k);
    match (position(rp.anchors[0]), position(rp.anchors[1])) {
        (Some(c), Some(o)) if c != o => Ok((c, o)),
        _ => Err(format!(
            "anchors must be two distinct keypoints of the part (OpenPose-18 indices in {:?}), got {:?}",
            rp.indices, rp.anchors
        )),
    }
}

/// Smallest `min_extent_px` a manifest may set: a pose narrower than a thousandth of a pixel
/// has no usable frame (its scale would reach the subnormal range, where the inverse loses the
/// model's precision).
pub const MIN_EXTENT_FLOOR: f64 = 1e-3;

/// Span, minimum observed keypoints and minimum extent are in range.
fn check_numbers(rp: &RawPart) -> Result<(), String> {
    let n = rp.indices.len();
    if !(1.0..=MAX_SPAN).contains(&rp.span) {
        return Err(format!(
            "span must be a number in [1, {MAX_SPAN}], got {}",
            rp.span
        ));
    }
    if rp.min_observed < 1 || rp.min_observed > n {
        return Err(format!(
            "min_observed must be in 1..={n}, got {}",
            rp.min_observed
        ));
    }
    if !(MIN_EXTENT_FLOOR..=MAX_COORDINATE).contains(&rp.min_extent_px) {
        return Err(format!(
            "min_extent_px must be a number in [{MIN_EXTENT_FLOOR}, {MAX_COORDINATE}] pixels, got {}",
            rp.min_extent_px
        ));
    }
    Ok(())
}

/// The ONNX file is a plain name inside the model directory, with a well-formed digest.
fn check_file(rp: &RawPart) -> Result<(), String> {
    let file = Path::new(&rp.file);
    if rp.file.is_empty()
        || file.is_absolute()
        || file.components().count() != 1
        || rp.file.contains("..")
    {
        return Err(format!(
            "file must be a plain file name inside the model directory, got {:?}",
            rp.file
        ));
    }
    if rp.sha256.len() != 64 || !rp.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(format!("sha256 must be 64 hex digits, got {:?}", rp.sha256));
    }
    Ok(())
}

/// The declared tensors are the contract's (CONTRACT section 5): one input `features`, float32
/// [null, 2d] (values·mask, mask) or [null, 2d + 5] (then the box row); one output `estimate`,
/// float32 [null, d + levels × n] (the point estimate, then with `radius_levels` the log
/// radius per level; levels strictly increasing in (0, 1)). Returns whether the part has the
/// box in its input.
fn check_tensors(rp: &RawPart) -> Result<bool, String> {
    let n = rp.indices.len();
    let d = 2 * n;
    let tensor = |name: &str, width: usize| TensorDecl {
        name: name.into(),
        dtype: "float32".into(),
        shape: vec![None, Some(width as i64)],
    };
    let box_input = if rp.inputs == [tensor("features", 2 * d)] {
        false
    } else if rp.inputs == [tensor("features", 2 * d + BOX_WIDTH)] {
        true
    } else {
        return Err(format!(
            "inputs must be one tensor features, float32 [null, {}] (values·mask, mask) or \
             [null, {}] (then the box) (CONTRACT section 5), got {:?}",
            2 * d,
            2 * d + BOX_WIDTH,
            rp.inputs
        ));
    };
    let levels = &rp.radius_levels;
    if levels.len() > MAX_LEVELS
        || levels.iter().any(|l| !(*l > 0.0 && *l < 1.0))
        || levels.windows(2).any(|w| w[0] >= w[1])
    {
        return Err(format!(
            "radius_levels must be at most {MAX_LEVELS} probabilities in (0, 1), strictly increasing, got {levels:?}"
        ));
    }
    let width = d + levels.len() * n;
    if rp.outputs != [tensor("estimate", width)] {
        let wider = rp
            .outputs
            .iter()
            .any(|t| t.shape.get(1) > Some(&Some(d as i64)));
        return Err(format!(
            "outputs must be one tensor estimate, float32 [null, {width}] (the point estimate{}) \
             (CONTRACT section 5), got {:?}",
            match levels.len() {
                0 if wider => " only: radius columns need radius_levels".to_string(),
                0 => String::new(),
                l => format!(
                    ", then the log radius of {l} level{}",
                    if l == 1 { "" } else { "s" }
                ),
            },
            rp.outputs
        ));
    }
    Ok(box_input)
}

/// Reads a part's ONNX file and checks its digest against the manifest; returns the bytes.
pub fn verify_file(part: &Part) -> Result<Vec<u8>, StartupError> {
    let bytes = std::fs::read(&part.path).map_err(|e| StartupError::ModelFile {
        path: part.path.clone(),
        reason: format!("cannot read it: {e}"),
    })?;
    let digest = hex::encode(Sha256::digest(&bytes));
    if digest != part.sha256 {
        return Err(StartupError::ModelFile {
            path: part.path.clone(),
            reason: format!(
                "sha256 is {digest} but the manifest says {}: the file is corrupt or does not \
                 belong to this manifest",
                part.sha256
            ),
        });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest_json() -> serde_json::Value {
        let part = |name: &str, idx: Vec<usize>, anchors: [usize; 2], d: usize| {
            serde_json::json!({
                "name": name, "indices": idx, "anchors": anchors, "span": 6.0,
                "min_observed": 2, "min_extent_px": 1.0, "file": format!("{name}.onnx"),
                "sha256": "ab".repeat(32),
                "inputs": [{"name": "features", "dtype": "float32", "shape": [null, 2 * d]}],
                "outputs": [{"name": "estimate", "dtype": "float32", "shape": [null, d]}],
                "network": {"hidden": 64}
            })
        };
        serde_json::json!({
            "schema_version": 3,
            "model": {"name": "m", "version": "1.0.0", "created": "now"},
            "layout": "openpose18",
            "keypoints": OPENPOSE18,
            "normalization": {"mode": "observed", "fill": 0.005},
            "parts": [part("head", vec![0, 14, 15, 16, 17], [16, 17], 10),
                      part("body", (1..=13).collect(), [2, 5], 26)],
            "training": {}, "extra": 1
        })
    }

    fn check(v: serde_json::Value) -> Result<Manifest, StartupError> {
        let raw: RawManifest = serde_json::from_value(v).unwrap();
        Manifest::validate(raw, Path::new("/m"), Path::new("/m/manifest.json"))
    }

    /// The default model's form: one whole-pose part with radii.
    fn whole_json() -> serde_json::Value {
        let mut v = manifest_json();
        v["parts"] = serde_json::json!([{
            "name": "pose", "indices": (0..18).collect::<Vec<_>>(), "anchors": [2, 5], "rotate": false,
            "span": 1.0, "min_observed": 3, "min_extent_px": 1.0, "file": "pose.onnx", "sha256": "cd".repeat(32),
            "inputs": [{"name": "features", "dtype": "float32", "shape": [null, 72]}],
            "outputs": [{"name": "estimate", "dtype": "float32", "shape": [null, 72]}],
            "radius_levels": [0.5, 0.9]
        }]);
        v
    }

    #[test]
    fn valid_manifest() {
        let m = check(manifest_json()).unwrap();
        assert_eq!(m.model_id(), "m@1.0.0");
        assert_eq!(m.parts[0].spec.name, "head");
        assert_eq!(m.parts[0].spec.anchors, (3, 4));
        assert_eq!(m.parts[1].spec.anchors, (1, 4));
        // without `rotate` (the older manifests) a part is rotated
        assert!(m.parts[0].spec.rotate && m.parts[1].spec.rotate);
        assert_eq!(m.parts[1].path, Path::new("/m/body.onnx"));
        assert!(m.parts[0].spec.radius_levels.is_empty());
        assert_eq!(m.parts[1].spec.out_width(), 26);
    }

    #[test]
    fn valid_whole_pose_manifest_with_radii() {
        let m = check(whole_json()).unwrap();
        assert_eq!(m.parts.len(), 1);
        let spec = &m.parts[0].spec;
        assert_eq!((spec.name, spec.n(), spec.anchors), ("pose", 18, (2, 5)));
        assert_eq!(spec.radius_levels, [0.5, 0.9]);
        assert_eq!((spec.radius_width(), spec.out_width()), (36, 72));
        assert_eq!(spec, &crate::transforms::whole_pose_part());
        // the same part without `rotate` (as the older manifests write it) is rotated
        let mut v = whole_json();
        v["parts"][0].as_object_mut().unwrap().remove("rotate");
        assert!(check(v).unwrap().parts[0].spec.rotate);
        // any disjoint parts are a model: e.g. the legs alone
        let mut v = manifest_json();
        v["parts"] = serde_json::json!([{
            "name": "legs", "indices": [8, 9, 10, 11, 12, 13], "anchors": [8, 11], "span": 2.0,
            "min_observed": 2, "min_extent_px": 1.0, "file": "legs.onnx", "sha256": "ef".repeat(32),
            "inputs": [{"name": "features", "dtype": "float32", "shape": [null, 24]}],
            "outputs": [{"name": "estimate", "dtype": "float32", "shape": [null, 12]}]
        }]);
        let m = check(v).unwrap();
        assert_eq!(
            (m.parts[0].spec.name, m.parts[0].spec.anchors),
            ("legs", (0, 3))
        );
    }

    /// The default model's form with the person box at the end of its features.
    fn with_box_json() -> serde_json::Value {
        let mut v = whole_json();
        v["parts"][0]["inputs"][0]["shape"][1] = 77.into();
        v
    }

    #[test]
    fn the_features_width_says_whether_the_box_is_read() {
        let m = check(with_box_json()).unwrap();
        assert!(m.parts[0].spec.box_input);
        let plain = check(whole_json()).unwrap();
        assert!(!plain.parts[0].spec.box_input);
        assert!(!check(manifest_json()).unwrap().parts[1].spec.box_input);
        // one part with the box, one without
        let mut v = manifest_json();
        v["parts"][1]["inputs"][0]["shape"][1] = (52 + 5).into();
        let m = check(v).unwrap();
        assert_eq!(
            m.parts.iter().map(|p| p.spec.box_input).collect::<Vec<_>>(),
            [false, true]
        );
    }

    #[test]
    fn inputs_of_another_form_are_refused() {
        let needle = "inputs must be one tensor features, float32 [null, 72] (values·mask, mask) \
                      or [null, 77] (then the box)";
        let features =
            serde_json::json!({"name": "features", "dtype": "float32", "shape": [null, 77]});
        for bad in [
            serde_json::json!({"name": "features", "dtype": "float32", "shape": [null, 76]}),
            serde_json::json!({"name": "features", "dtype": "float32", "shape": [null, 36]}),
            serde_json::json!({"name": "features", "dtype": "float32", "shape": [1, 77]}),
            serde_json::json!({"name": "features", "dtype": "float64", "shape": [null, 77]}),
            serde_json::json!({"name": "values", "dtype": "float32", "shape": [null, 77]}),
        ] {
            rejects_from(
                with_box_json(),
                |v| v["parts"][0]["inputs"][0] = bad.clone(),
                needle,
            );
        }
        // the schema-2 form (values, mask and box apart), or a second input
        rejects_from(
            with_box_json(),
            |v| {
                v["parts"][0]["inputs"] = serde_json::json!([
                    {"name": "values", "dtype": "float32", "shape": [null, 36]},
                    {"name": "mask", "dtype": "float32", "shape": [null, 36]},
                    {"name": "box", "dtype": "float32", "shape": [null, 5]}])
            },
            needle,
        );
        rejects_from(
            with_box_json(),
            |v| {
                v["parts"][0]["inputs"]
                    .as_array_mut()
                    .unwrap()
                    .push(features.clone())
            },
            needle,
        );
    }

    #[test]
    fn outputs_of_another_form_are_refused() {
        let needle = "outputs must be one tensor estimate, float32 [null, 72] (the point \
                      estimate, then the log radius of 2 levels)";
        for bad in [
            serde_json::json!([{"name": "estimate", "dtype": "float32", "shape": [null, 36]}]),
            serde_json::json!([{"name": "imputed", "dtype": "float32", "shape": [null, 72]}]),
            serde_json::json!([{"name": "imputed", "dtype": "float32", "shape": [null, 36]},
                               {"name": "radius", "dtype": "float32", "shape": [null, 36]}]),
        ] {
            rejects_from(
                whole_json(),
                |v| v["parts"][0]["outputs"] = bad.clone(),
                needle,
            );
        }
        // radius columns without radius levels
        rejects_from(
            whole_json(),
            |v| {
                v["parts"][0]
                    .as_object_mut()
                    .unwrap()
                    .remove("radius_levels");
            },
            "outputs must be one tensor estimate, float32 [null, 36] (the point estimate only: radius \
             columns need radius_levels)",
        );
    }

    fn rejects(mutate: impl Fn(&mut serde_json::Value), needle: &str) {
        rejects_from(manifest_json(), mutate, needle)
    }

    fn rejects_from(
        mut v: serde_json::Value,
        mutate: impl Fn(&mut serde_json::Value),
        needle: &str,
    ) {
        mutate(&mut v);
        let err = check(v).unwrap_err().to_string();
        assert!(err.contains(needle), "{err:?} should mention {needle:?}");
    }

    #[test]
    fn invalid_manifests() {
        rejects(
            |v| v["schema_version"] = 4.into(),
            "schema_version 4 is not supported",
        );
        rejects(
            |v| v["schema_version"] = 2.into(),
            "sdrgain reexport --model DIR",
        );
        rejects(|v| v["layout"] = "coco17".into(), "layout");
        rejects(|v| v["normalization"]["mode"] = "paper".into(), "observed");
        rejects(
            |v| v["parts"][0]["indices"] = serde_json::json!([0, 14, 15, 15, 16]),
            "twice",
        );
        rejects(
            |v| v["parts"][0]["indices"] = serde_json::json!([0, 14, 15, 16, 18]),
            "OpenPose-18 indices",
        );
        rejects(
            |v| v["parts"][1]["anchors"] = serde_json::json!([5, 5]),
            "anchors must be two distinct keypoints",
        );
        rejects(
            |v| v["parts"][1]["min_extent_px"] = serde_json::json!(1e-300),
            "min_extent_px must be a number in [0.001,",
        );
        rejects(
            |v| v["parts"][1]["anchors"] = serde_json::json!([2, 16]),
            "anchors must be two distinct keypoints",
        );
        rejects(
            |v| v["parts"][1]["indices"] = serde_json::json!((0..13).collect::<Vec<_>>()),
            "already in parts[0]",
        );
        rejects(
            |v| v["parts"][0]["name"] = "".into(),
            "name must not be empty",
        );
        rejects(|v| v["parts"][1]["name"] = "head".into(), "twice");
        rejects(|v| v["parts"][0]["file"] = "../x.onnx".into(), "plain file");
        rejects(|v| v["parts"][0]["sha256"] = "xyz".into(), "sha256");
        rejects(
            |v| v["parts"][0]["inputs"][0]["name"] = "x".into(),
            "inputs must be",
        );
        rejects(
            |v| v["parts"][1]["outputs"][0]["shape"] = serde_json::json!([null, 10]),
            "outputs must be",
        );
        rejects(|v| v["parts"][1]["min_observed"] = 0.into(), "min_observed");
        rejects(
            |v| v["parts"][1]["min_observed"] = 14.into(),
            "min_observed must be in 1..=13",
        );
        rejects(|v| v["parts"][1]["span"] = 0.5.into(), "span");
        rejects(
            |v| v["parts"][1]["span"] = 1000.5.into(),
            "span must be a number in [1, 1000]",
        );
        rejects(|v| v["parts"][0]["span"] = f64::MAX.into(), "span");
        rejects(|v| v["parts"] = serde_json::json!([]), "at least one part");
        // the radius columns and the levels must agree
        let whole = whole_json;
        rejects_from(
            whole(),
            |v| v["parts"][0]["radius_levels"] = serde_json::json!([]),
            "estimate, float32 [null, 36] (the point estimate only: radius columns need radius_levels)",
        );
        rejects_from(
            whole(),
            |v| v["parts"][0]["radius_levels"] = serde_json::json!([0.9, 0.5]),
            "increasing",
        );
        rejects_from(
            whole(),
            |v| v["parts"][0]["radius_levels"] = serde_json::json!([0.5, 1.0]),
            "(0, 1)",
        );
        rejects_from(
            whole(),
            |v| v["parts"][0]["radius_levels"] = serde_json::json!([0.5, 0.8, 0.9]),
            "estimate, float32 [null, 90] (the point estimate, then the log radius of 3 levels)",
        );
        rejects(
            |v| v["parts"][0]["radius_levels"] = serde_json::json!([0.5]),
            "estimate, float32 [null, 15] (the point estimate, then the log radius of 1 level)",
        );
    }

    /// Found by the `transforms` fuzz target: a span the manifest accepted (f64::MAX) made the
    /// scale infinite, so every imputed keypoint came out NaN. With the largest span now
    /// accepted, the widest valid pose still normalizes to finite values.
    #[test]
    fn largest_span_keeps_the_transform_finite() {
        let mut v = manifest_json();
        v["parts"][0]["span"] = MAX_SPAN.into();
        v["parts"][1]["span"] = MAX_SPAN.into();
        let m = check(v).unwrap();
        let max = crate::layout::MAX_COORDINATE;
        let mut pose = crate::layout::CanonicalPose {
            xy: [[0.0; 2]; 18],
            observed: [true; 18],
        };
        for (i, xy) in pose.xy.iter_mut().enumerate() {
            *xy = if i % 2 == 0 { [0.0, max] } else { [max, 0.0] };
        }
        pose.observed[4] = false;
        pose.observed[17] = false;
        for part in &m.parts {
            let f = crate::transforms::forward(&pose, &part.spec);
            assert_eq!(f.frame.status, crate::transforms::Status::Imputed);
            assert!(
                f.frame.scale.is_finite(),
                "{}: {}",
                part.spec.name,
                f.frame.scale
            );
            assert!(f.normalized().iter().all(|x| (*x as f32).is_finite()));
            let out = vec![1.0f32; part.spec.d()];
            let mut completed = [[0.0; 2]; 18];
            let mut imputed = [false; 18];
            let radius = vec![1.0f32; part.spec.out_width() - part.spec.d()];
            let merged = crate::transforms::Merged {
                completed: &mut completed,
                imputed: &mut imputed,
                radii: &mut [None; 18],
            };
            let left =
                crate::transforms::inverse_into(&pose, &part.spec, &f.frame, &out, &radius, merged);
            assert_eq!(left, 0);
            assert!(imputed.iter().any(|f| *f));
            assert!(completed.iter().flatten().all(|x| x.is_finite()));
        }
    }

    #[test]
    fn digest_mismatch_is_reported() {
        let dir = std::env::temp_dir().join(format!("sdr-gain-manifest-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("x.onnx");
        std::fs::write(&path, b"hello").unwrap();
        let mut part = Part {
            spec: crate::transforms::contract_parts()[0].clone(),
            path: path.clone(),
            sha256: "00".repeat(32),
        };
        let err = verify_file(&part).unwrap_err().to_string();
        assert!(err.contains("corrupt"), "{err}");
        part.sha256 = hex::encode(Sha256::digest(b"hello"));
        assert_eq!(verify_file(&part).unwrap(), b"hello");
        part.path = dir.join("missing.onnx");
        assert!(
            verify_file(&part)
                .unwrap_err()
                .to_string()
                .contains("cannot read")
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
