//! Property tests of the transforms (CONTRACT sections 2-4, 6) and of the served pipeline's
//! promise that observed keypoints are never altered.

mod common;

use std::sync::OnceLock;

use proptest::prelude::*;
use sdr_gain::{
    CompleteRequest, Core, CoreConfig, Metrics,
    core::Pose,
    layout::{self, CanonicalPose, Keypoint, Layout, OP18_LEN},
    transforms::{self, PartSpec, Status, contract_parts},
};

/// Relative closeness: |a − b| ≤ tol · max(1, |a|, |b|).
fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * 1f64.max(a.abs()).max(b.abs())
}

/// A canonical pose: per keypoint (x, y, observed).
fn canonical() -> impl Strategy<Value = CanonicalPose> {
    prop::collection::vec(
        (0.0f64..5000.0, 0.0f64..5000.0, prop::bool::weighted(0.7)),
        OP18_LEN,
    )
    .prop_map(|kps| {
        let mut p = CanonicalPose {
            xy: [[0.0; 2]; OP18_LEN],
            observed: [false; OP18_LEN],
        };
        for (i, (x, y, o)) in kps.into_iter().enumerate() {
            if o {
                p.xy[i] = [x, y];
                p.observed[i] = true;
            }
        }
        p
    })
}

fn specs() -> Vec<PartSpec> {
    let mut parts = contract_parts();
    // The trainer's current manifests use 3 or 6; any span >= 1 must round-trip.
    parts[0].span = 3.0;
    parts
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// forward → inverse recovers the observed keypoints (and normalized → rotated the rotated
    /// ones) within 1e-9 relative.
    #[test]
    fn forward_inverse_round_trip(pose in canonical()) {
        for spec in specs() {
            let f = transforms::forward(&pose, &spec);
            if !matches!(f.frame.status, Status::Imputed | Status::Complete) {
                continue;
            }
            let n = spec.n();
            let back = transforms::inverse_all(&spec, &f.frame, f.normalized());
            for (j, &idx) in spec.indices.iter().enumerate() {
                if !pose.observed[idx] {
                    continue;
                }
                let rx = f.normalized()[j] * f.frame.scale + f.frame.origin[0];
                let ry = f.normalized()[n + j] * f.frame.scale + f.frame.origin[1];
                prop_assert!(close(rx, f.rotated()[j], 1e-9), "rotated x {} vs {}", rx, f.rotated()[j]);
                prop_assert!(close(ry, f.rotated()[n + j], 1e-9), "rotated y {} vs {}", ry, f.rotated()[n + j]);
                prop_assert!(close(back[j][0], pose.xy[idx][0], 1e-9), "x {} vs {}", back[j][0], pose.xy[idx][0]);
                prop_assert!(close(back[j][1], pose.xy[idx][1], 1e-9), "y {} vs {}", back[j][1], pose.xy[idx][1]);
            }
        }
    }

    /// θ is the acute angle in (−π/2, π/2]; the rotated anchor line is horizontal.
    #[test]
    fn angle_is_acute_and_levels_the_anchors(pose in canonical()) {
        for spec in specs() {
            let (theta, centre) = transforms::rotation(&pose, &spec);
            prop_assert!(theta > -std::f64::consts::FRAC_PI_2 && theta <= std::f64::consts::FRAC_PI_2);
            let r = spec.indices[spec.anchors.0];
            let l = spec.indices[spec.anchors.1];
            if pose.observed[r] && pose.observed[l] && pose.xy[r] != pose.xy[l] {
                prop_assert_eq!(centre, pose.xy[r]);
                let (s, c) = theta.sin_cos();
                let rl = transforms::rotate(pose.xy[l], c, s, centre);
                prop_assert!(rl[1].abs() <= 1e-9 * rl[0].abs().max(1.0), "anchor not level: {:?}", rl);
            } else {
                prop_assert_eq!((theta, centre), (0.0, [0.0, 0.0]));
            }
        }
    }

    /// Without both anchors there is no rotation, whatever else is observed.
    #[test]
    fn missing_anchor_means_no_rotation(mut pose in canonical(), which in 0usize..2) {
        for spec in specs() {
            let a = if which == 0 { spec.anchors.0 } else { spec.anchors.1 };
            pose.observed[spec.indices[a]] = false;
            let f = transforms::forward(&pose, &spec);
            prop_assert_eq!(f.frame.theta, 0.0);
            prop_assert_eq!(f.frame.centre, [0.0, 0.0]);
        }
    }

    /// Every observed point at one spot: degenerate (or too few observed), never imputed.
    #[test]
    fn degenerate_poses_are_not_completed(x in 0.0f64..5000.0, y in 0.0f64..5000.0, count in 0usize..14, jitter in 0.0f64..0.49) {
        for spec in specs() {
            let mut pose = CanonicalPose { xy: [[0.0; 2]; OP18_LEN], observed: [false; OP18_LEN] };
            for (k, &idx) in spec.indices.iter().enumerate().take(count) {
                pose.xy[idx] = [x + jitter * (k % 2) as f64, y];
                pose.observed[idx] = true;
            }
            let f = transforms::forward(&pose, &spec);
            let seen = count.min(spec.n());
            let want = if seen < spec.min_observed { Status::TooFewObserved } else { Status::Degenerate };
            prop_assert_eq!(f.frame.status, want);
        }
    }

    /// The observed box is centred in [0, 1] and spans 1/span of it on its long axis.
    #[test]
    fn normalization_centres_the_observed_box(pose in canonical()) {
        for spec in specs() {
            let f = transforms::forward(&pose, &spec);
            if f.frame.status != Status::Imputed {
                continue;
            }
            let n = spec.n();
            for axis in 0..2 {
                let vals: Vec<f64> = (0..n).filter(|&j| f.mask()[j] == 1.0).map(|j| f.normalized()[axis * n + j]).collect();
                let lo = vals.iter().cloned().fold(f64::INFINITY, f64::min);
                let hi = vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                prop_assert!((0.5 * (lo + hi) - 0.5).abs() < 1e-9);
                prop_assert!(hi - lo <= 1.0 / spec.span + 1e-9);
            }
        }
    }
}

fn core() -> &'static Core {
    static CORE: OnceLock<Core> = OnceLock::new();
    CORE.get_or_init(|| {
        Core::new(common::load_model(), CoreConfig::default(), Metrics::new()).expect("core")
    })
}

/// A request pose in `layout`: some keypoints null, some below the threshold, the rest observed.
fn request_pose(layout: Layout) -> impl Strategy<Value = Vec<Keypoint>> {
    prop::collection::vec(
        prop_oneof![
            1 => Just(None),
            1 => (0.0f64..2000.0, 0.0f64..2000.0, 0.0f64..0.3).prop_map(|(x, y, c)| Some([x, y, c])),
            4 => (0.0f64..2000.0, 0.0f64..2000.0, 0.3f64..1.0).prop_map(|(x, y, c)| Some([x, y, c])),
        ],
        layout.len(),
    )
}

fn layouts() -> impl Strategy<Value = Layout> {
    prop_oneof![
        Just(Layout::Openpose18),
        Just(Layout::Coco17),
        Just(Layout::Body25)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// Through the real model: every keypoint that is not flagged imputed comes back bit for
    /// bit as sent; only missing keypoints of completed parts are imputed; imputed ones are
    /// finite and keep the sent confidence.
    #[test]
    fn observed_keypoints_are_never_altered(
        (layout, poses) in layouts().prop_flat_map(|l| (Just(l), prop::collection::vec(request_pose(l), 1..6))),
        min_confidence in prop_oneof![Just(0.0), 0.0f64..0.5],
    ) {
        let req = CompleteRequest {
            layout,
            min_confidence,
            poses: poses.iter().map(|k| Pose { keypoints: k.clone(), bbox: None }).collect(),
        };
        let resp = core().complete_blocking(&req).expect("complete");
        prop_assert_eq!(resp.poses.len(), poses.len());
        for (sent, got) in poses.iter().zip(&resp.poses) {
            prop_assert_eq!(got.keypoints.len(), sent.len());
            for (j, (s, g)) in sent.iter().zip(&got.keypoints).enumerate() {
                let observed = layout::is_observed(s, min_confidence);
                if got.imputed[j] {
                    prop_assert!(!observed, "keypoint {} was observed but imputed", j);
                    let [x, y, c] = g.expect("imputed keypoint present");
                    prop_assert!(x.is_finite() && y.is_finite());
                    prop_assert_eq!(c, s.map_or(0.0, |k| k[2]));
                } else {
                    prop_assert_eq!(
                        g.map(|k| k.map(f64::to_bits)),
                        s.map(|k| k.map(f64::to_bits)),
                        "keypoint {} changed", j
                    );
                }
            }
            // BODY_25 mid_hip and feet are never completed.
            if layout == Layout::Body25 {
                prop_assert!(!got.imputed[8] && got.imputed[19..].iter().all(|f| !f));
            }
            // One status per part of the model.
            let statuses: Vec<Status> = got.parts.0.iter().map(|(_, s)| *s).collect();
            prop_assert_eq!(statuses.len(), core().info().parts.len());
            // Radii exactly for the imputed keypoints, finite, positive and increasing.
            let radius = got.radius.as_ref().expect("the default model gives radii");
            prop_assert_eq!(radius.len(), sent.len());
            for (j, r) in radius.iter().enumerate() {
                prop_assert_eq!(r.is_some(), got.imputed[j], "radius of keypoint {}", j);
                if let Some(r) = r {
                    let r = r.as_slice();
                    prop_assert!(r.len() == 2 && r[0] > 0.0 && r[0] < r[1] && r[1].is_finite(), "{:?}", r);
                }
            }
        }
    }
}
