//! Writes the seed corpus `fuzz/seeds/<target>/` from real requests: the COCO test poses of
//! `tests/fixtures/golden.json` (written by the trainer) and the shipped manifest.
//!
//! ```sh
//! cargo run --manifest-path fuzz/Cargo.toml --example seeds
//! ```
//!
//! Not instrumented and not part of `scripts/fuzz`: the seeds are committed; rerun this when
//! the fixtures or the request formats change. The output is deterministic.

use std::{
    collections::BTreeSet,
    fs,
    path::{Path, PathBuf},
};

use prost::Message;
use sdr_gain::{
    grpc::pb,
    layout::{BODY25, COCO17, Keypoint, Layout, OPENPOSE18},
};
use sdr_gain_fuzz::{SHIPPED_MANIFEST, encode};
use serde_json::{Value, json};

/// One golden case: the sent OpenPose-18 keypoints (and person box, when the case has one)
/// and the model's outputs per part.
struct Case {
    id: i64,
    keypoints: Vec<Keypoint>,
    bbox: Option<[f64; 4]>,
    outputs: Vec<Vec<f64>>,
    statuses: Vec<String>,
}

/// The repository root (the fuzz crate's parent).
fn root() -> PathBuf {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR"));
    fuzz.parent().unwrap_or(fuzz).to_path_buf()
}

/// The shipped manifest's part names, in its order.
fn part_names() -> Vec<String> {
    let manifest: Value = serde_json::from_str(SHIPPED_MANIFEST).expect("manifest");
    manifest["parts"]
        .as_array()
        .expect("parts")
        .iter()
        .map(|p| p["name"].as_str().expect("part name").to_string())
        .collect()
}

fn load_cases() -> Vec<Case> {
    let text = fs::read_to_string(root().join("tests/fixtures/golden.json")).expect("golden.json");
    let golden: Value = serde_json::from_str(&text).expect("golden.json is JSON");
    golden["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .map(|c| {
            assert_eq!(c["layout"], "openpose18");
            let keypoints = serde_json::from_value(c["keypoints"].clone()).expect("keypoints");
            // the parts in the shipped manifest's order, as the transforms target reads them
            let (statuses, outputs) = part_names()
                .iter()
                .map(|name| {
                    let p = &c["parts"][name.as_str()];
                    let out = p["model_output"]
                        .as_array()
                        .map(|a| a.iter().filter_map(Value::as_f64).collect())
                        .unwrap_or_default();
                    (p["status"].as_str().unwrap_or("").to_string(), out)
                })
                .unzip();
            Case {
                id: c["id"].as_i64().expect("id"),
                keypoints,
                bbox: serde_json::from_value(c["bbox"].clone())
                    .expect("bbox: four numbers or null"),
                outputs,
                statuses,
            }
        })
        .collect()
}

/// The first case of each combination of part statuses, then every 50th, 12 at most.
fn pick(cases: &[Case]) -> Vec<&Case> {
    let mut seen = BTreeSet::new();
    let mut picked: Vec<&Case> = cases
        .iter()
        .filter(|c| seen.insert(c.statuses.clone()))
        .collect();
    for c in cases.iter().step_by(50) {
        if picked.len() >= 12 {
            break;
        }
        if !picked.iter().any(|p| p.id == c.id) {
            picked.push(c);
        }
    }
    picked.sort_by_key(|c| c.id);
    picked
}

/// OpenPose-18 keypoints in another layout, by name. BODY_25's mid_hip is the hips' midpoint
/// when both are present (as OpenPose would see it), its feet are not detected (null).
fn convert(op18: &[Keypoint], layout: Layout) -> Vec<Keypoint> {
    let by_name = |name: &str| OPENPOSE18.iter().position(|n| *n == name).map(|i| op18[i]);
    match layout {
        Layout::Openpose18 => op18.to_vec(),
        Layout::Coco17 => COCO17.iter().map(|n| by_name(n).expect("name")).collect(),
        Layout::Body25 => BODY25
            .iter()
            .map(|n| match *n {
                "mid_hip" => match (by_name("r_hip").flatten(), by_name("l_hip").flatten()) {
                    (Some([rx, ry, rc]), Some([lx, ly, lc])) if rc > 0.0 && lc > 0.0 => {
                        Some([0.5 * (rx + lx), 0.5 * (ry + ly), rc.min(lc)])
                    }
                    _ => None,
                },
                n => by_name(n).flatten(),
            })
            .collect(),
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    fs::write(dir.join(name), bytes).expect("write a seed");
}

/// The target's seed folder, emptied of generated seeds; `regress-*` files (inputs that once
/// failed, kept so every run replays them) stay.
fn fresh_dir(target: &str) -> PathBuf {
    let dir = root().join("fuzz/seeds").join(target);
    fs::create_dir_all(&dir).expect("create the seed folder");
    for entry in fs::read_dir(&dir).expect("list the seed folder") {
        let path = entry.expect("a seed").path();
        let keep = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("regress-"));
        if !keep {
            fs::remove_file(&path).expect("remove an old seed");
        }
    }
    dir
}

/// One pose of a request: its keypoints in a layout and its person box, if any.
type Pose = (Vec<Keypoint>, Option<[f64; 4]>);

fn request_json(layout: Layout, min_confidence: f64, poses: &[Pose]) -> Vec<u8> {
    let poses: Vec<Value> = poses
        .iter()
        .map(|(k, bbox)| match bbox {
            Some(b) => json!({ "keypoints": k, "bbox": b }),
            None => json!({ "keypoints": k }),
        })
        .collect();
    let body = json!({"layout": layout.as_str(), "min_confidence": min_confidence, "poses": poses});
    serde_json::to_vec(&body).expect("encode")
}

fn openpose_doc(poses: &[Vec<Keypoint>]) -> Vec<u8> {
    let people: Vec<Value> = poses
        .iter()
        .map(|k| {
            // OpenPose writes an undetected keypoint as 0, 0, 0.
            let flat: Vec<f64> = k.iter().flat_map(|p| p.unwrap_or([0.0; 3])).collect();
            json!({
                "person_id": [-1],
                "pose_keypoints_2d": flat,
                "face_keypoints_2d": [],
                "hand_left_keypoints_2d": [],
                "hand_right_keypoints_2d": [],
                "pose_keypoints_3d": [],
                "face_keypoints_3d": [],
                "hand_left_keypoints_3d": [],
                "hand_right_keypoints_3d": []
            })
        })
        .collect();
    serde_json::to_vec(&json!({"version": 1.3, "people": people})).expect("encode")
}

fn pb_request(layout: Layout, min_confidence: f64, poses: &[Pose]) -> pb::CompleteRequest {
    pb::CompleteRequest {
        layout: match layout {
            Layout::Openpose18 => pb::Layout::Openpose18,
            Layout::Coco17 => pb::Layout::Coco17,
            Layout::Body25 => pb::Layout::Body25,
        } as i32,
        min_confidence,
        poses: poses
            .iter()
            .map(|(k, bbox)| pb::Pose {
                keypoints: k
                    .iter()
                    .map(|p| {
                        // gRPC has no null: a missing keypoint is c = 0.
                        let [x, y, c] = p.unwrap_or([0.0; 3]);
                        pb::Keypoint { x, y, c }
                    })
                    .collect(),
                bbox: bbox.map(|[x_min, y_min, x_max, y_max]| pb::BoundingBox {
                    x_min,
                    y_min,
                    x_max,
                    y_max,
                }),
            })
            .collect(),
    }
}

/// A `transforms` target input (see `fuzz_targets/transforms.rs` for the format).
fn transforms_input(
    layout: Layout,
    min_confidence: f64,
    custom: bool,
    keypoints: &[Keypoint],
    bbox: Option<[f64; 4]>,
    outputs: &[Vec<f64>],
) -> Vec<u8> {
    let layout_index = Layout::ALL
        .iter()
        .position(|l| *l == layout)
        .expect("layout") as u8;
    let mut out = vec![layout_index | if custom { 0x04 } else { 0 }];
    encode::value(&mut out, min_confidence);
    if custom {
        for p in 0..outputs.len() {
            encode::value(&mut out, 6.0);
            out.push(2 + p as u8);
            encode::value(&mut out, 1.0);
        }
    }
    for k in keypoints {
        match k {
            None => out.push(0),
            Some(v) => {
                out.push(1);
                for x in v {
                    encode::value(&mut out, *x);
                }
            }
        }
    }
    match bbox {
        None => out.push(0),
        Some(b) => {
            out.push(1);
            for v in b {
                encode::value(&mut out, v);
            }
        }
    }
    for part in outputs {
        for v in part {
            out.extend_from_slice(&((v.clamp(0.0, 1.0) * 65535.0).round() as u16).to_le_bytes());
        }
    }
    out
}

fn main() {
    let cases = load_cases();
    let picked = pick(&cases);
    let layouts = Layout::ALL;

    let dir = fresh_dir("http_json");
    for (i, c) in picked.iter().enumerate() {
        let layout = layouts[i % 3];
        let mc = [0.0, 0.0, 0.1][i % 3];
        let kps = convert(&c.keypoints, layout);
        write(
            &dir,
            &format!("case{:03}-{layout}.json", c.id),
            &request_json(layout, mc, &[(kps, c.bbox)]),
        );
    }
    for layout in layouts {
        let poses: Vec<Pose> = picked
            .iter()
            .take(4)
            .map(|c| (convert(&c.keypoints, layout), c.bbox))
            .collect();
        write(
            &dir,
            &format!("frame4-{layout}.json"),
            &request_json(layout, 0.05, &poses),
        );
    }

    let dir = fresh_dir("http_openpose");
    for (i, c) in picked.iter().enumerate() {
        let layout = [Layout::Body25, Layout::Openpose18, Layout::Coco17][i % 3];
        write(
            &dir,
            &format!("case{:03}-{layout}.json", c.id),
            &openpose_doc(&[convert(&c.keypoints, layout)]),
        );
    }
    let two: Vec<Vec<Keypoint>> = picked
        .iter()
        .take(2)
        .map(|c| convert(&c.keypoints, Layout::Body25))
        .collect();
    write(&dir, "frame2-body25.json", &openpose_doc(&two));
    write(&dir, "no-people.json", &openpose_doc(&[]));

    let dir = fresh_dir("grpc_proto");
    for (i, c) in picked.iter().enumerate() {
        let layout = layouts[i % 3];
        let pose = (convert(&c.keypoints, layout), c.bbox);
        let req = pb_request(layout, [0.0, 0.1][i % 2], &[pose]);
        write(
            &dir,
            &format!("complete-case{:03}-{layout}.pb", c.id),
            &req.encode_to_vec(),
        );
        let frame = pb::CompleteStreamRequest {
            frame_id: c.id as u64,
            request: Some(req),
        };
        write(
            &dir,
            &format!("stream-case{:03}-{layout}.pb", c.id),
            &frame.encode_to_vec(),
        );
    }
    let poses: Vec<Pose> = picked
        .iter()
        .take(4)
        .map(|c| (c.keypoints.clone(), c.bbox))
        .collect();
    write(
        &dir,
        "complete-frame4-openpose18.pb",
        &pb_request(Layout::Openpose18, 0.0, &poses).encode_to_vec(),
    );

    let dir = fresh_dir("transforms");
    for (i, c) in picked.iter().enumerate() {
        let layout = layouts[i % 3];
        let kps = convert(&c.keypoints, layout);
        let custom = i % 4 == 3;
        let name = format!(
            "case{:03}-{layout}{}.bin",
            c.id,
            if custom { "-constants" } else { "" }
        );
        write(
            &dir,
            &name,
            &transforms_input(layout, [0.0, 0.1][i % 2], custom, &kps, c.bbox, &c.outputs),
        );
    }

    let dir = fresh_dir("manifest");
    write(&dir, "shipped.json", SHIPPED_MANIFEST.as_bytes());
    write(
        &dir,
        "shipped-paper.json",
        include_bytes!("../../models/sdr-gain-paper/manifest.json"),
    );
    let mut minimal: Value = serde_json::from_str(SHIPPED_MANIFEST).expect("manifest");
    if let Some(obj) = minimal.as_object_mut() {
        for key in ["training", "data", "evaluation"] {
            obj.remove(key);
        }
    }
    write(
        &dir,
        "minimal.json",
        &serde_json::to_vec_pretty(&minimal).expect("encode"),
    );
    println!(
        "seeds written under {}",
        root().join("fuzz/seeds").display()
    );
}
