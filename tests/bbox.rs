//! The person box (`bbox` of a pose, the box row of a model's `features`, CONTRACT section 5) with
//! real ONNX Runtime on a model written by the test (`common::onnx`): which files a manifest
//! may pair with, the box row reaching the model alone and packed with other jobs, the
//! reload self-check, and a model without the input ignoring the box.

mod common;

use std::time::Duration;

use common::{
    PERSON18, load_model_from,
    onnx::{BoxModel, write_box_model},
    paper_model_dir,
};
use sdr_gain::{
    CompleteRequest, Core, CoreConfig, Metrics, Model, ModelOptions, Provider,
    batcher::BatcherConfig,
    core::{CompletedPose, Pose},
    layout::Layout,
};

/// The legs (r_knee, r_ankle, l_knee, l_ankle) missing.
const LEGS: [usize; 4] = [9, 10, 12, 13];

fn pose(missing: &[usize], bbox: Option<[f64; 4]>) -> Pose {
    Pose {
        keypoints: (0..18)
            .map(|k| (!missing.contains(&k)).then_some(PERSON18[k]))
            .collect(),
        bbox,
    }
}

fn request(poses: Vec<Pose>) -> CompleteRequest {
    CompleteRequest {
        layout: Layout::Openpose18,
        min_confidence: 0.0,
        poses,
    }
}

fn load(dir: std::path::PathBuf) -> Result<Model, String> {
    Model::load(&ModelOptions {
        dir,
        provider: Provider::Cpu,
        ort_library: None,
        intra_op_threads: 1,
    })
    .map_err(|e| e.to_string())
}

/// The imputed keypoints of `p`, in pixels.
fn imputed(p: &CompletedPose) -> Vec<(usize, [f64; 2])> {
    p.keypoints
        .iter()
        .zip(&p.imputed)
        .enumerate()
        .filter(|(_, (_, i))| **i)
        .map(|(j, (k, _))| {
            let [x, y, _] = k.expect("an imputed keypoint");
            (j, [x, y])
        })
        .collect()
}

/// Every imputed keypoint of `p` is at `at` (the box model puts them at the box's first
/// corner), within what float32 at the model boundary leaves.
fn all_at(p: &CompletedPose, at: [f64; 2], what: &str) {
    let got = imputed(p);
    assert_eq!(
        got.iter().map(|(j, _)| *j).collect::<Vec<_>>(),
        LEGS,
        "{what}"
    );
    for (j, xy) in got {
        assert!(
            (xy[0] - at[0]).abs() < 1e-2 && (xy[1] - at[1]).abs() < 1e-2,
            "{what}: keypoint {j} at {xy:?}, want {at:?}"
        );
    }
}

#[test]
fn the_files_tensors_must_be_the_manifests() {
    common::load_model(); // ONNX Runtime found from the repository root, as the server does
    let ok = write_box_model("box-ok", &BoxModel::default());
    let model = load(ok.clone()).expect("box model loads");
    assert!(model.specs()[0].box_input);
    let refused = |name: &str, m: BoxModel, needle: &str| {
        let dir = write_box_model(name, &m);
        let e = load(dir.clone())
            .err()
            .unwrap_or_else(|| panic!("{name} loads"));
        assert!(
            e.contains(needle),
            "{name}: {e:?} should contain {needle:?}"
        );
        assert!(e.contains("pose.onnx"), "{name}: {e:?} names the file");
        std::fs::remove_dir_all(dir).ok();
    };
    refused(
        "box-undeclared",
        BoxModel {
            manifest_box: false,
            ..BoxModel::default()
        },
        "tensor features must be float32 [N, 72]",
    );
    refused(
        "box-missing",
        BoxModel {
            file_box_width: 0,
            ..BoxModel::default()
        },
        "tensor features must be float32 [N, 77]",
    );
    refused(
        "box-narrow",
        BoxModel {
            file_box_width: 4,
            ..BoxModel::default()
        },
        "tensor features must be float32 [N, 77]",
    );
    refused(
        "box-input-name",
        BoxModel {
            file_input: "values",
            ..BoxModel::default()
        },
        "inputs must be exactly `features` (CONTRACT section 5), the file has [\"values\"]",
    );
    refused(
        "box-output-name",
        BoxModel {
            file_output: "imputed",
            ..BoxModel::default()
        },
        "outputs must be exactly `estimate` (CONTRACT section 5), the file has [\"imputed\"]",
    );
    std::fs::remove_dir_all(ok).ok();
}

#[test]
fn the_box_row_reaches_the_model_and_without_a_box_it_is_zeros() {
    for rotate in [true, false] {
        let dir = write_box_model(
            &format!("box-rows-{rotate}"),
            &BoxModel {
                rotate,
                ..BoxModel::default()
            },
        );
        let core = Core::new(
            load_model_from(dir.clone()),
            CoreConfig::default(),
            Metrics::new(),
        )
        .expect("core");
        assert!(core.info().parts[0].uses_bbox);
        let bbox = [101.5, 322.25, 205.0, 630.0];
        let resp = core
            .complete_blocking(&request(vec![
                pose(&LEGS, Some(bbox)),
                pose(&LEGS, None),
                pose(&[], Some(bbox)),
            ]))
            .expect("complete");
        all_at(&resp.poses[0], [bbox[0], bbox[1]], "with a box");
        // without a box the row is zeros: the model's output is the part's origin, not the
        // box corner
        let without = imputed(&resp.poses[1]);
        assert_eq!(without.len(), LEGS.len());
        assert!(
            without.iter().all(|(_, xy)| (xy[0] - bbox[0]).abs() > 1.0),
            "{without:?}"
        );
        // a complete pose never reaches the model: its box changes nothing
        assert!(resp.poses[2].imputed.iter().all(|i| !i));
        drop(core);
        std::fs::remove_dir_all(dir).ok();
    }
}

#[test]
fn a_keypoint_without_a_finite_model_output_stays_missing_and_the_rest_is_answered() {
    let dir = write_box_model(
        "box-nan",
        &BoxModel {
            rotate: false,
            sqrt_shift: true,
            ..BoxModel::default()
        },
    );
    let metrics = Metrics::new();
    let core = Core::new(
        load_model_from(dir.clone()),
        CoreConfig::default(),
        metrics.clone(),
    )
    .expect("the model is finite on the warm-up rows, so it loads");
    // A box from the image's corner lies before the pose's origin: sqrt of a negative number.
    let before_origin = [0.0, 0.0, 205.0, 630.0];
    // A box inside the observed keypoints' frame: finite.
    let inside = [101.5, 350.0, 205.0, 630.0];
    let resp = core
        .complete_blocking(&request(vec![
            pose(&LEGS, Some(inside)),
            pose(&LEGS, Some(before_origin)),
            pose(&LEGS, None),
        ]))
        .expect("one pose without a finite answer does not fail the request");
    for (i, want) in [(0, true), (1, false), (2, true)] {
        let p = &resp.poses[i];
        let got: Vec<usize> = imputed(p).into_iter().map(|(j, _)| j).collect();
        assert_eq!(got, if want { LEGS.to_vec() } else { vec![] }, "pose {i}");
        assert!(
            imputed(p)
                .iter()
                .all(|(_, xy)| xy.iter().all(|v| v.is_finite())),
            "pose {i}: {:?}",
            p.keypoints
        );
        // the part went through the model either way
        assert_eq!(p.parts.0[0].1.as_str(), "imputed", "pose {i}");
    }
    // the pose left unanswered is exactly as sent: its legs missing, the rest untouched
    for (j, k) in resp.poses[1].keypoints.iter().enumerate() {
        assert_eq!(
            *k,
            (!LEGS.contains(&j)).then_some(PERSON18[j]),
            "keypoint {j}"
        );
    }
    // The reload self-check's probe with its box meets the same NaN: the model is refused,
    // naming why, and the probe counts in no served metric.
    let e = core
        .reload(load_model_from(dir.clone()))
        .expect_err("refused by the self-check")
        .to_string();
    assert!(e.contains("no usable output"), "{e}");
    let text = metrics.render();
    for needle in [
        "sdr_gain_model_outputs_unusable_total{part=\"pose\"} 4",
        "sdr_gain_keypoints_imputed_total{part=\"pose\"} 8",
        "sdr_gain_poses_total{outcome=\"incomplete\"} 1",
        "sdr_gain_poses_total{outcome=\"imputed\"} 2",
    ] {
        assert!(text.contains(needle), "missing {needle}");
    }
    drop(core);
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn packed_jobs_keep_each_its_own_box() {
    let dir = write_box_model("box-packed", &BoxModel::default());
    // no inline runs and a wait window: concurrent requests are packed into one batch
    let config = CoreConfig {
        batcher: BatcherConfig {
            max_wait: Duration::from_millis(30),
            inline_max_poses: 0,
            ..BatcherConfig::default()
        },
        ..CoreConfig::default()
    };
    let metrics = Metrics::new();
    let core = Core::new(load_model_from(dir.clone()), config, metrics.clone()).expect("core");
    let boxes: Vec<Option<[f64; 4]>> = (0..8)
        .map(|i| {
            let d = 10.0 * f64::from(i);
            (i % 3 != 1).then_some([100.0 + d, 320.0 + d, 210.0 + d, 640.0])
        })
        .collect();
    let answers: Vec<_> = std::thread::scope(|s| {
        let jobs: Vec<_> = boxes
            .iter()
            .map(|b| {
                let core = core.clone();
                // two poses per job, the box on the second only
                s.spawn(move || {
                    core.complete_blocking(&request(vec![pose(&LEGS, None), pose(&LEGS, *b)]))
                })
            })
            .collect();
        jobs.into_iter().map(|j| j.join().unwrap()).collect()
    });
    let reference = imputed(&answers[0].as_ref().unwrap().poses[0]);
    for (i, (answer, b)) in answers.iter().zip(&boxes).enumerate() {
        let resp = answer.as_ref().expect("complete");
        assert_eq!(
            imputed(&resp.poses[0]),
            reference,
            "job {i}: the pose without a box"
        );
        match b {
            Some(b) => all_at(&resp.poses[1], [b[0], b[1]], &format!("job {i}")),
            None => assert_eq!(imputed(&resp.poses[1]), reference, "job {i}"),
        }
    }
    // fewer session runs than jobs: some ran packed together
    let runs = metrics
        .render()
        .lines()
        .find_map(|l| l.strip_prefix("sdr_gain_batch_size_poses_count{part=\"pose\"} "))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .expect("the batch size metric");
    assert!(
        runs < boxes.len() as f64,
        "{runs} session runs for {} jobs",
        boxes.len()
    );
    drop(core);
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn reload_self_checks_a_box_model_and_a_plain_model_ignores_the_box() {
    let core = Core::new(
        load_model_from(paper_model_dir()),
        CoreConfig::default(),
        Metrics::new(),
    )
    .expect("core");
    assert!(core.info().parts.iter().all(|p| !p.uses_bbox));
    // the paper model reads no box: a pose with one is answered as without
    let bbox = [105.0, 325.0, 200.0, 625.0];
    let resp = core
        .complete_blocking(&request(vec![pose(&LEGS, Some(bbox)), pose(&LEGS, None)]))
        .expect("complete");
    assert_eq!(resp.poses[0].keypoints, resp.poses[1].keypoints);
    assert_eq!(resp.poses[0].radius, resp.poses[1].radius);
    let dir = write_box_model("box-reload", &BoxModel::default());
    let info = core.reload(load_model_from(dir.clone())).expect("reload");
    assert_eq!(info.id.as_ref(), "box-test@0.0.1");
    assert!(info.parts[0].uses_bbox);
    let resp = core
        .complete_blocking(&request(vec![pose(&LEGS, Some(bbox))]))
        .expect("complete");
    all_at(&resp.poses[0], [bbox[0], bbox[1]], "after the reload");
    std::fs::remove_dir_all(dir).ok();
}
