//! The poses a run sends, from a file: either the golden fixtures the trainer writes
//! (`tests/fixtures/golden.json`: real held-out COCO test poses, each case's input with its
//! hidden keypoints null or at confidence 0) or requests in the service's own format
//! (`POST /v1/complete` bodies: one object, or an array of them).

use std::path::{Path, PathBuf};

use sdr_gain::{
    CompleteRequest,
    json::parse_json,
    layout::{Keypoint, Layout},
};
use serde::Deserialize;

/// Where the fixtures are when `--poses` is not given: the working directory's copy, else
/// the one in the repository this binary was built from.
pub fn default_path() -> Option<PathBuf> {
    let relative = Path::new("tests/fixtures/golden.json");
    if relative.is_file() {
        return Some(relative.to_path_buf());
    }
    // This package is `loadgen/` of the repository.
    let built = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(relative);
    built.is_file().then_some(built)
}

/// The poses of a run, all in one layout.
#[derive(Clone, Debug)]
pub struct PoseSet {
    /// Layout of every pose.
    pub layout: Layout,
    /// Missing-keypoint threshold sent with every request.
    pub min_confidence: f64,
    /// The poses, in file order (requests cycle through them).
    pub poses: Vec<Vec<Keypoint>>,
    /// Which format the file was: `golden` or `requests`.
    pub format: &'static str,
}

/// The golden fixture file (only the fields a request needs).
#[derive(Deserialize)]
struct Golden {
    /// One case per held-out pose.
    cases: Vec<GoldenCase>,
}

/// One golden case: the input side of it.
#[derive(Deserialize)]
struct GoldenCase {
    /// Layout of `keypoints`.
    layout: Layout,
    /// Threshold of the case.
    min_confidence: f64,
    /// The pose as sent: hidden keypoints are null or have confidence 0.
    keypoints: Vec<Keypoint>,
}

/// Reads `path` (named `flag` in errors).
pub fn load(path: &Path, flag: &str) -> Result<PoseSet, String> {
    let bytes = std::fs::read(path)
        .map_err(|e| format!("{flag} {}: cannot read it: {e}", path.display()))?;
    parse(&bytes).map_err(|e| format!("{flag} {}: {e}", path.display()))
}

/// Parses a golden fixture file or a request file.
pub fn parse(bytes: &[u8]) -> Result<PoseSet, String> {
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| format!("not JSON: {e}"))?;
    let is_golden = value.get("cases").is_some();
    let (format, groups) = if is_golden {
        let golden: Golden = serde_json::from_value(value)
            .map_err(|e| format!("not a golden fixture file (cases[]): {e}"))?;
        let groups = golden
            .cases
            .into_iter()
            .map(|c| (c.layout, c.min_confidence, vec![c.keypoints]))
            .collect::<Vec<_>>();
        ("golden", groups)
    } else {
        let requests: Vec<CompleteRequest> = if value.is_array() {
            parse_json(bytes).map_err(|e| format!("not an array of requests: {e}"))?
        } else {
            vec![parse_json(bytes).map_err(|e| format!("not a request: {e}"))?]
        };
        let groups = requests
            .into_iter()
            .map(|r| {
                let poses = r.poses.into_iter().map(|p| p.keypoints).collect();
                (r.layout, r.min_confidence, poses)
            })
            .collect();
        ("requests", groups)
    };
    let mut set: Option<PoseSet> = None;
    for (layout, min_confidence, poses) in groups {
        let set = set.get_or_insert_with(|| PoseSet {
            layout,
            min_confidence,
            poses: Vec::new(),
            format,
        });
        if set.layout != layout || set.min_confidence.to_bits() != min_confidence.to_bits() {
            return Err(format!(
                "mixes layouts or thresholds ({} min_confidence {} and {} min_confidence {}); \
                 a run sends one layout and threshold, so use one per file",
                set.layout.as_str(),
                set.min_confidence,
                layout.as_str(),
                min_confidence
            ));
        }
        set.poses.extend(poses);
    }
    match set {
        Some(s) if !s.poses.is_empty() => Ok(s),
        _ => Err("holds no poses".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_golden_fixtures() {
        let Some(path) = default_path() else {
            panic!("tests/fixtures/golden.json is part of the repository");
        };
        let set = load(&path, "--poses").unwrap();
        assert_eq!(set.format, "golden");
        assert_eq!(set.layout, Layout::Openpose18);
        assert!(set.poses.len() >= 100, "{} poses", set.poses.len());
        assert!(set.poses.iter().all(|p| p.len() == 18));
        // Held-out test poses have hidden keypoints (null or confidence 0).
        let hidden = set
            .poses
            .iter()
            .flatten()
            .filter(|k| k.is_none_or(|[_, _, c]| c <= 0.0))
            .count();
        assert!(hidden > 0);
    }

    #[test]
    fn reads_requests_one_or_many() {
        let one = br#"{"layout": "coco17", "min_confidence": 0.1,
            "poses": [{"keypoints": [[1,2,0.9], null]}, {"keypoints": []}]}"#;
        let set = parse(one).unwrap();
        assert_eq!(
            (set.format, set.layout, set.poses.len()),
            ("requests", Layout::Coco17, 2)
        );
        assert_eq!(set.poses[0], vec![Some([1.0, 2.0, 0.9]), None]);
        let many = br#"[{"poses": [{"keypoints": [null]}]}, {"poses": [{"keypoints": [null]}]}]"#;
        assert_eq!(parse(many).unwrap().poses.len(), 2);
    }

    #[test]
    fn bad_files_say_why() {
        assert!(parse(b"{").unwrap_err().starts_with("not JSON"));
        assert!(parse(br#"{"poses": []}"#).unwrap_err().contains("no poses"));
        let e = parse(br#"{"poses": [{"keypoints": [[1, 2]]}]}"#).unwrap_err();
        assert!(e.contains("poses[0].keypoints"), "{e}");
        let mixed = br#"[{"layout": "coco17", "poses": [{"keypoints": []}]},
                        {"layout": "body25", "poses": [{"keypoints": []}]}]"#;
        assert!(parse(mixed).unwrap_err().contains("mixes layouts"));
        assert!(parse(br#"{"cases": 3}"#).unwrap_err().contains("golden"));
    }
}
