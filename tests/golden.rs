//! Golden parity with the trainer, for each shipped model (`tests/fixtures/golden.json`: the
//! default model; `golden-wide.json`: its `wide` profile; `golden-paper.json`: the
//! paper-architecture model; the list is `common::SHIPPED`): every intermediate of
//! the contract (rotation, reduction, normalization) within 1e-5, the real ONNX Runtime
//! outputs (point estimate and radii) within 1e-5 of the trainer's, and the served pipeline's
//! final keypoints within 1e-3 px and radii within 1e-3 px.

mod common;

use std::path::{Path, PathBuf};

use sdr_gain::{
    CompleteRequest, Core, CoreConfig, Metrics,
    core::Pose,
    layout::{self, Keypoint, Layout},
    transforms,
};
use serde::Deserialize;

#[derive(Deserialize)]
struct Golden {
    manifest: String,
    tolerance: Tolerance,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Tolerance {
    intermediate: f64,
    pixels: f64,
}

#[derive(Deserialize)]
struct Case {
    id: i64,
    layout: Layout,
    min_confidence: f64,
    keypoints: Vec<Keypoint>,
    parts: std::collections::HashMap<String, PartCase>,
    completed: Vec<Option<[f64; 2]>>,
    imputed: Vec<bool>,
    /// Pixel radii per keypoint (null where not imputed); absent for a model without radii.
    #[serde(default)]
    radius: Option<Vec<Option<Vec<f64>>>>,
    /// The person box `[x_min, y_min, x_max, y_max]` sent with the pose; absent or null: none.
    #[serde(default)]
    bbox: Option<[f64; 4]>,
}

#[derive(Deserialize)]
struct PartCase {
    status: String,
    theta: f64,
    centre: [f64; 2],
    origin: [f64; 2],
    scale: [f64; 2],
    rotated: Vec<f64>,
    mask: Vec<f64>,
    normalized: Vec<f64>,
    model_output: Option<Vec<f64>>,
    #[serde(default)]
    model_radius: Option<Vec<f64>>,
    /// The part's box row as the trainer computed it (float64; CONTRACT section 5); absent
    /// for a model that does not read the box.
    #[serde(default, rename = "box")]
    box_row: Option<Vec<f64>>,
}

/// Extra fixture files to check besides the shipped ones (`common::SHIPPED`), for a model
/// not shipped, such as one being trained: `SDR_GAIN_GOLDEN_EXTRA`, paths separated by `:`.
/// The model of each is the directory of the fixture file when it holds a `manifest.json`,
/// else the fixture's `manifest` as for the shipped ones.
const EXTRA_ENV: &str = "SDR_GAIN_GOLDEN_EXTRA";

/// The model directory the fixtures were written for: the manifest path is taken relative to
/// the crate root (an absolute path from the trainer's machine is re-rooted at `models/`).
fn model_dir_of(manifest: &str) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let p = Path::new(manifest);
    let manifest_path = if p.is_relative() {
        root.join(p)
    } else if p.exists() {
        p.to_path_buf()
    } else {
        let s = manifest.replace('\\', "/");
        match s.rfind("models/") {
            Some(i) => root.join(&s[i..]),
            None => p.to_path_buf(),
        }
    };
    manifest_path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(common::model_dir)
}

/// A fixture file and the model directory it is checked against.
struct Fixture {
    /// The file, as named in messages.
    name: String,
    /// Its content.
    golden: Golden,
    /// The model directory.
    model_dir: PathBuf,
}

/// Every fixture file with its name and model; a missing one fails the test (the trainer
/// writes every shipped one), as does a missing extra one (`SDR_GAIN_GOLDEN_EXTRA`).
fn load_all() -> Vec<Fixture> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let extra = std::env::var(EXTRA_ENV).unwrap_or_default();
    let shipped = common::SHIPPED
        .iter()
        .map(|(dir, file)| (root.join(file), Some(*dir)));
    let extra = extra
        .split(':')
        .filter(|p| !p.is_empty())
        .map(|p| (PathBuf::from(p), None));
    shipped
        .chain(extra)
        .map(|(path, shipped_dir)| {
            let name = path.display().to_string();
            let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
                panic!(
                    "golden fixtures {name}: {e}; the trainer writes them (python -m sdrgain train / \
                     train-paper / fixtures)"
                )
            });
            let golden: Golden =
                serde_json::from_str(&text).unwrap_or_else(|e| panic!("{name} parses: {e}"));
            let beside = path.parent().filter(|d| d.join("manifest.json").is_file());
            let model_dir = match beside {
                Some(dir) if shipped_dir.is_none() => dir.to_path_buf(),
                _ => model_dir_of(&golden.manifest),
            };
            // a shipped fixture file written for another model directory would check the
            // wrong model (or the right one twice)
            if let Some(dir) = shipped_dir {
                assert!(
                    model_dir.ends_with(dir),
                    "{name} was written for {}, not {dir} (python -m sdrgain fixtures --model ../{dir})",
                    golden.manifest
                );
            }
            Fixture {
                name,
                golden,
                model_dir,
            }
        })
        .collect()
}

fn load_model(dir: &Path) -> sdr_gain::Model {
    sdr_gain::Model::load(&sdr_gain::ModelOptions {
        dir: dir.to_path_buf(),
        provider: sdr_gain::Provider::Cpu,
        ort_library: None,
        intra_op_threads: 1,
    })
    .unwrap_or_else(|e| panic!("model {}: {e}", dir.display()))
}

/// One pose's `features` row in float32 (CONTRACT section 5), built from the fixture's own
/// normalized values, mask and box row: values·mask, mask and, for a model with the box in its
/// input, the box row.
fn model_inputs(normalized: &[f64], mask: &[f64], box_row: Option<&[f64]>) -> Vec<f32> {
    let masked = normalized.iter().zip(mask).map(|(v, m)| v * m);
    masked
        .chain(mask.iter().copied())
        .chain(box_row.into_iter().flatten().copied())
        .map(|v| v as f32)
        .collect()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

fn assert_vec(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            close(*g, *w, tol),
            "{what}[{i}]: got {g}, want {w} (tol {tol})"
        );
    }
}

#[test]
fn intermediates_and_model_outputs_match_the_trainer() {
    for f in load_all() {
        intermediates_of(&f.name, &f.golden, &f.model_dir);
    }
}

fn intermediates_of(name: &str, golden: &Golden, model_dir: &Path) {
    assert!(!golden.cases.is_empty(), "{name}: fixtures have no cases");
    let model = load_model(model_dir);
    let specs = model.specs();
    let mut sessions = model.sessions().expect("sessions");
    let tol = golden.tolerance.intermediate;
    let mut checked_outputs = 0;
    let mut checked_radii = 0;
    let mut checked_boxes = 0;
    let mut with_bbox = 0;
    for case in &golden.cases {
        with_bbox += usize::from(case.bbox.is_some());
        let ctx = |part: &str, what: &str| format!("{name} case {} {part} {what}", case.id);
        assert_eq!(case.keypoints.len(), case.layout.len(), "case {}", case.id);
        let pose = layout::to_openpose18(case.layout, &case.keypoints, case.min_confidence);
        for (p, spec) in specs.iter().enumerate() {
            let want = case
                .parts
                .get(spec.name)
                .unwrap_or_else(|| panic!("case {} has no part {}", case.id, spec.name));
            let f = transforms::forward(&pose, spec);
            assert_eq!(
                f.frame.status.as_str(),
                want.status,
                "{}",
                ctx(spec.name, "status")
            );
            assert!(
                close(f.frame.theta, want.theta, tol),
                "{}: {} vs {}",
                ctx(spec.name, "theta"),
                f.frame.theta,
                want.theta
            );
            assert_vec(
                &ctx(spec.name, "centre"),
                &f.frame.centre,
                &want.centre,
                tol,
            );
            assert_vec(
                &ctx(spec.name, "origin"),
                &f.frame.origin,
                &want.origin,
                tol,
            );
            assert_vec(
                &ctx(spec.name, "scale"),
                &[f.frame.scale, f.frame.scale],
                &want.scale,
                tol,
            );
            assert_vec(&ctx(spec.name, "rotated"), f.rotated(), &want.rotated, tol);
            assert_vec(&ctx(spec.name, "mask"), f.mask(), &want.mask, 0.0);
            assert_vec(
                &ctx(spec.name, "normalized"),
                f.normalized(),
                &want.normalized,
                tol,
            );
            let box_row = transforms::box_row(case.bbox, &f.frame);
            match &want.box_row {
                Some(expected) => {
                    assert!(
                        spec.box_input,
                        "{}: the fixture has a box row but the model has no box input",
                        ctx(spec.name, "box")
                    );
                    assert_vec(&ctx(spec.name, "box"), &box_row, expected, tol);
                    checked_boxes += 1;
                }
                None => assert!(
                    !(spec.box_input && f.frame.status == transforms::Status::Imputed),
                    "{}: the model has a box input but the fixture no box row",
                    ctx(spec.name, "box")
                ),
            }
            match &want.model_output {
                None => assert_ne!(
                    f.frame.status,
                    transforms::Status::Imputed,
                    "{}: the trainer did not run the model",
                    ctx(spec.name, "model_output")
                ),
                Some(expected) => {
                    // the trainer's inputs, so that the model's parity does not rest on the
                    // server's preprocessing (checked above)
                    let boxed = want.box_row.as_deref().filter(|_| spec.box_input);
                    let features = model_inputs(&want.normalized, &want.mask, boxed);
                    let mut out = Vec::new();
                    sessions.parts[p]
                        .run(&features, 1, &mut out)
                        .expect("ORT run");
                    let got: Vec<f64> = out.iter().map(|&v| f64::from(v)).collect();
                    let (point, log_radius) = got.split_at(spec.d());
                    // the graph gives log radii; the fixture has the radii (CONTRACT section 5)
                    let radius: Vec<f64> = log_radius.iter().map(|r| r.exp()).collect();
                    assert_vec(&ctx(spec.name, "model_output"), point, expected, tol);
                    checked_outputs += 1;
                    match &want.model_radius {
                        Some(r) => {
                            assert_vec(&ctx(spec.name, "model_radius"), &radius, r, tol);
                            checked_radii += 1;
                        }
                        None => assert!(
                            radius.is_empty(),
                            "{}: the trainer's model has no radii",
                            ctx(spec.name, "model_radius")
                        ),
                    }
                }
            }
        }
    }
    assert!(checked_outputs > 0, "{name}: no case ran the model");
    let with_radii = specs.iter().any(|s| !s.radius_levels.is_empty());
    assert_eq!(
        checked_radii > 0,
        with_radii,
        "{name}: radii checked iff the model has them"
    );
    let with_box = specs.iter().any(|s| s.box_input);
    assert_eq!(
        checked_boxes > 0,
        with_box,
        "{name}: box rows checked iff the model has a box input"
    );
    eprintln!(
        "golden {name}: {} cases ({with_bbox} with a bbox), {checked_outputs} model outputs \
         ({checked_radii} with radii), {checked_boxes} box rows checked against ONNX Runtime",
        golden.cases.len()
    );
}

/// A one-row run goes through tensors bound to the session once (`model::OneRow`), a larger
/// batch through the plain run: every fixture case run alone must give what the same case gives
/// inside one batch of all of them, so the bound tensors see each new input and the two paths
/// agree (float32 answers do not depend on the batch: docs/BENCHMARKS.md).
#[test]
fn one_row_runs_match_one_batched_run() {
    for f in load_all() {
        let model = load_model(&f.model_dir);
        let mut sessions = model.sessions().expect("sessions");
        for (p, spec) in model.specs().iter().enumerate() {
            let mut features = Vec::new();
            for case in &f.golden.cases {
                let pose = layout::to_openpose18(case.layout, &case.keypoints, case.min_confidence);
                let fwd = transforms::forward(&pose, spec);
                if fwd.frame.status != transforms::Status::Imputed {
                    continue;
                }
                let box_row = transforms::box_row(case.bbox, &fwd.frame);
                let boxed = spec.box_input.then_some(&box_row[..]);
                features.extend(model_inputs(fwd.normalized(), fwd.mask(), boxed));
            }
            let part = &mut sessions.parts[p];
            let w = part.in_width();
            let rows = features.len() / w;
            assert!(rows > 1, "{}: {} rows to run", f.name, rows);
            let mut batched = Vec::new();
            part.run(&features, rows, &mut batched)
                .expect("batched run");
            let width = batched.len() / rows;
            for r in 0..rows {
                let mut alone = Vec::new();
                part.run(&features[r * w..(r + 1) * w], 1, &mut alone)
                    .expect("one-row run");
                assert_eq!(alone.len(), width, "{} row {r}: output width", f.name);
                let want = &batched[r * width..(r + 1) * width];
                for (i, (a, b)) in alone.iter().zip(want).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-6 * b.abs().max(1.0),
                        "{} part {} row {r} output {i}: alone {a}, in the batch {b}",
                        f.name,
                        spec.name
                    );
                }
            }
            eprintln!(
                "{}: part {}, {rows} rows alone and batched agree",
                f.name, spec.name
            );
        }
    }
}

#[test]
fn served_pipeline_matches_the_trainer() {
    for f in load_all() {
        served_pipeline_of(&f.golden, &f.model_dir);
    }
}

fn served_pipeline_of(golden: &Golden, model_dir: &Path) {
    let core =
        Core::new(load_model(model_dir), CoreConfig::default(), Metrics::new()).expect("core");
    let tol = golden.tolerance.pixels;
    // One request per case (its own layout and threshold), then all of one kind as a batch.
    for case in &golden.cases {
        let req = CompleteRequest {
            layout: case.layout,
            min_confidence: case.min_confidence,
            poses: vec![Pose {
                keypoints: case.keypoints.clone(),
                bbox: case.bbox,
            }],
        };
        let resp = core.complete_blocking(&req).expect("complete");
        check_case(case, &resp.poses[0], tol);
    }
    let batchable: Vec<&Case> = golden
        .cases
        .iter()
        .filter(|c| c.layout == Layout::Openpose18 && c.min_confidence == 0.0)
        .collect();
    let req = CompleteRequest {
        layout: Layout::Openpose18,
        min_confidence: 0.0,
        poses: batchable
            .iter()
            .map(|c| Pose {
                keypoints: c.keypoints.clone(),
                bbox: c.bbox,
            })
            .collect(),
    };
    let resp = core.complete_blocking(&req).expect("complete batch");
    for (case, pose) in batchable.iter().zip(&resp.poses) {
        check_case(case, pose, tol);
    }
}

fn check_case(case: &Case, pose: &sdr_gain::core::CompletedPose, tol: f64) {
    assert_eq!(
        pose.imputed, case.imputed,
        "case {}: imputed flags",
        case.id
    );
    match (&case.radius, &pose.radius) {
        (None, None) => {}
        (Some(want), Some(got)) => {
            assert_eq!(want.len(), got.len(), "case {}: radius length", case.id);
            for (j, (w, g)) in want.iter().zip(got).enumerate() {
                match (w, g) {
                    (None, None) => {}
                    (Some(w), Some(g)) => assert_vec(
                        &format!("case {} keypoint {j} radius", case.id),
                        g.as_slice(),
                        w,
                        tol,
                    ),
                    _ => panic!("case {} keypoint {j}: radius {g:?}, want {w:?}", case.id),
                }
            }
        }
        (w, g) => panic!("case {}: radius {g:?}, want {w:?}", case.id),
    }
    for (j, (got, want)) in pose.keypoints.iter().zip(&case.completed).enumerate() {
        let sent = case.keypoints[j];
        let observed = layout::is_observed(&sent, case.min_confidence);
        match want {
            None => assert_eq!(
                *got, sent,
                "case {} keypoint {j}: not completed, must come back as sent",
                case.id
            ),
            Some([x, y]) if observed => {
                // Observed: bit for bit as sent.
                assert_eq!(
                    *got, sent,
                    "case {} keypoint {j}: observed must be unchanged",
                    case.id
                );
                assert_eq!(
                    got.map(|k| [k[0], k[1]]),
                    Some([*x, *y]),
                    "case {} keypoint {j}",
                    case.id
                );
            }
            Some([x, y]) => {
                let Some([gx, gy, gc]) = got else {
                    panic!(
                        "case {} keypoint {j}: expected a completed keypoint",
                        case.id
                    )
                };
                assert!(
                    close(*gx, *x, tol) && close(*gy, *y, tol),
                    "case {} keypoint {j}: got ({gx}, {gy}), want ({x}, {y}) within {tol} px",
                    case.id
                );
                assert_eq!(
                    *gc,
                    sent.map_or(0.0, |k| k[2]),
                    "case {} keypoint {j}: confidence",
                    case.id
                );
            }
        }
    }
}
