//! Tensors of the Open Inference Protocol, as both transports hand them over: the inputs
//! `KEYPOINTS` (and the optional `BBOX`) to the core's poses, and the core's answer to the
//! output tensors. The wire forms (JSON `data`, the REST binary extension, gRPC typed
//! contents and raw contents) are the transports'; this module sees only numbers or
//! little-endian bytes.

use crate::{
    core::{CompleteResponse, Pose},
    error::Error,
    layout::Layout,
};

/// The input tensor of the poses: `[N, K, 3]` FP32, x, y, c per keypoint.
pub const KEYPOINTS: &str = "KEYPOINTS";
/// The optional input tensor of the person boxes: `[N, 4]` FP32, x_min, y_min, x_max, y_max
/// per pose of `KEYPOINTS`.
pub const BBOX: &str = "BBOX";
/// Output: per pose and keypoint, filled in by the model (BOOL `[N, K]`).
pub const IMPUTED: &str = "IMPUTED";
/// Output: per pose and part (manifest order), the part's status (BYTES `[N, P]`).
pub const PART_STATUS: &str = "PART_STATUS";

/// The data of an input tensor as it arrived.
#[derive(Debug, Clone, PartialEq)]
pub enum InputData {
    /// Typed values (JSON `data`, gRPC `fp32_contents`), row-major.
    Fp32(Vec<f32>),
    /// Raw little-endian bytes (gRPC `raw_input_contents`, the REST binary extension), and
    /// where they came from (for the error message).
    Raw(Vec<u8>, String),
    /// No data at all.
    None,
}

/// One input tensor of a request.
#[derive(Debug, Clone, PartialEq)]
pub struct InputTensor {
    /// Tensor name.
    pub name: String,
    /// OIP datatype name (`FP32`, ...).
    pub datatype: String,
    /// Shape.
    pub shape: Vec<i64>,
    /// Its data.
    pub data: InputData,
}

/// The data of an output tensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum OutputData {
    /// FP32 values.
    Fp32(Vec<f32>),
    /// BOOL values.
    Bool(Vec<bool>),
    /// BYTES values (UTF-8 names).
    Bytes(Vec<&'static str>),
}

impl OutputData {
    /// The OIP datatype name.
    pub fn datatype(&self) -> &'static str {
        match self {
            OutputData::Fp32(_) => "FP32",
            OutputData::Bool(_) => "BOOL",
            OutputData::Bytes(_) => "BYTES",
        }
    }

    /// The raw form (gRPC `raw_output_contents`, the REST binary extension): little-endian
    /// FP32, one byte per BOOL, each BYTES element as a 4-byte little-endian length and its
    /// bytes.
    pub fn to_raw(&self) -> Vec<u8> {
        match self {
            OutputData::Fp32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            OutputData::Bool(v) => v.iter().map(|&b| u8::from(b)).collect(),
            OutputData::Bytes(v) => {
                let mut out = Vec::with_capacity(v.iter().map(|s| 4 + s.len()).sum());
                for s in v {
                    // names of a few bytes: the length fits
                    out.extend((s.len() as u32).to_le_bytes());
                    out.extend(s.as_bytes());
                }
                out
            }
        }
    }
}

/// One output tensor of an answer.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputTensor {
    /// Tensor name.
    pub name: String,
    /// Shape.
    pub shape: Vec<i64>,
    /// Its data.
    pub data: OutputData,
}

/// The name of the radius output of probability `level` (0.5 → `RADIUS_50`).
pub fn radius_name(level: f64) -> String {
    let percent = level * 100.0;
    if (percent - percent.round()).abs() < 1e-9 {
        format!("RADIUS_{}", percent.round() as i64)
    } else {
        format!("RADIUS_{percent}").replace('.', "_")
    }
}

/// The poses of the `KEYPOINTS` tensor (`inputs[index]`): FP32, shape `[N, K, 3]` with K the
/// layout's keypoints, as many values as the shape says. Every keypoint is present (a tensor
/// has no nulls): one is missing when its c ≤ min_confidence, as in the other APIs. The
/// poses have no box ([`boxes_of`] gives them theirs).
pub fn poses_of(input: &InputTensor, index: usize, layout: Layout) -> Result<Vec<Pose>, Error> {
    let at = format!("inputs[{index}]");
    check_fp32(input, &at, KEYPOINTS)?;
    let k = layout.len();
    let shape_rule = || {
        format!(
            "{KEYPOINTS} must be [N, {k}, 3] (x, y, c per keypoint) for layout {layout}, got {}",
            super::shown(&input.shape)
        )
    };
    let [n, kk, three] = input.shape[..] else {
        return Err(Error::invalid(format!("{at}.shape"), shape_rule()));
    };
    if n < 0 || kk != k as i64 || three != 3 {
        return Err(Error::invalid(format!("{at}.shape"), shape_rule()));
    }
    let want = usize::try_from(n)
        .ok()
        .and_then(|n| n.checked_mul(k * 3))
        .ok_or_else(|| Error::invalid(format!("{at}.shape"), shape_rule()))?;
    let values = fp32_values(input, &at, KEYPOINTS, want)?;
    Ok(values
        .chunks_exact(k * 3)
        .map(|pose| Pose {
            keypoints: pose
                .chunks_exact(3)
                .map(|v| Some([f64::from(v[0]), f64::from(v[1]), f64::from(v[2])]))
                .collect(),
            bbox: None,
        })
        .collect())
}

/// The person boxes of the optional `BBOX` tensor (`inputs[index]`): FP32, shape `[N, 4]`
/// (x_min, y_min, x_max, y_max per pose) with N the `poses` of `KEYPOINTS`, one box per pose.
pub fn boxes_of(input: &InputTensor, index: usize, poses: usize) -> Result<Vec<[f64; 4]>, Error> {
    let at = format!("inputs[{index}]");
    check_fp32(input, &at, BBOX)?;
    if input.shape[..] != [poses as i64, 4] {
        return Err(Error::invalid(
            format!("{at}.shape"),
            format!(
                "{BBOX} must be [N, 4] (x_min, y_min, x_max, y_max per pose) with N = \
                 {KEYPOINTS}' N ({poses}), got {}",
                super::shown(&input.shape)
            ),
        ));
    }
    let values = fp32_values(input, &at, BBOX, poses * 4)?;
    Ok(values
        .chunks_exact(4)
        .map(|b| [b[0], b[1], b[2], b[3]].map(f64::from))
        .collect())
}

/// The input `name` is FP32.
fn check_fp32(input: &InputTensor, at: &str, name: &str) -> Result<(), Error> {
    if input.datatype != "FP32" {
        return Err(Error::invalid(
            format!("{at}.datatype"),
            format!(
                "{name} must be FP32, got {}",
                super::shown_str(&input.datatype)
            ),
        ));
    }
    Ok(())
}

/// The `want` FP32 values of the input `name` (at `at`, of a shape already checked), typed
/// or raw little-endian.
fn fp32_values(input: &InputTensor, at: &str, name: &str, want: usize) -> Result<Vec<f32>, Error> {
    match &input.data {
        InputData::Fp32(v) => {
            if v.len() != want {
                return Err(Error::invalid(
                    format!("{at}.data"),
                    format!(
                        "{name} of shape {:?} needs {want} values, got {}",
                        input.shape,
                        v.len()
                    ),
                ));
            }
            Ok(v.clone())
        }
        InputData::Raw(bytes, from) => {
            if Some(bytes.len()) != want.checked_mul(4) {
                return Err(Error::invalid(
                    from.clone(),
                    format!(
                        "{name} of shape {:?} needs {} bytes (FP32, little-endian), got {}",
                        input.shape,
                        want.saturating_mul(4),
                        bytes.len()
                    ),
                ));
            }
            Ok(bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        }
        InputData::None => Err(Error::invalid(
            format!("{at}.data"),
            format!("{name} carries no data"),
        )),
    }
}

/// Every output tensor of `resp` (whose request had `k` keypoints per pose and a model of
/// `parts` parts), in the order the model metadata lists them: KEYPOINTS, IMPUTED,
/// PART_STATUS, then one RADIUS_* per level (0 where the keypoint was not imputed).
pub fn outputs_of(resp: &CompleteResponse, k: usize, parts: usize) -> Vec<OutputTensor> {
    let n = resp.poses.len();
    let (ni, ki, pi) = (n as i64, k as i64, parts as i64);
    let mut keypoints = Vec::with_capacity(n * k * 3);
    let mut imputed = Vec::with_capacity(n * k);
    let mut status = Vec::with_capacity(n * parts);
    let levels = resp.radius_levels.as_deref().unwrap_or_default();
    let mut radii: Vec<Vec<f32>> = levels.iter().map(|_| Vec::with_capacity(n * k)).collect();
    for pose in &resp.poses {
        for kp in &pose.keypoints {
            // requests from tensors carry no nulls, so every keypoint is present
            let [x, y, c] = kp.unwrap_or([0.0; 3]);
            keypoints.extend([x as f32, y as f32, c as f32]);
        }
        imputed.extend(&pose.imputed);
        status.extend(pose.parts.0.iter().map(|(_, s)| s.as_str()));
        for (l, out) in radii.iter_mut().enumerate() {
            match &pose.radius {
                Some(r) => out.extend(r.iter().map(|r| {
                    r.and_then(|r| r.as_slice().get(l).copied())
                        .map_or(0.0, |v| v as f32)
                })),
                None => out.extend(std::iter::repeat_n(0.0, k)),
            }
        }
    }
    let mut out = vec![
        OutputTensor {
            name: KEYPOINTS.into(),
            shape: vec![ni, ki, 3],
            data: OutputData::Fp32(keypoints),
        },
        OutputTensor {
            name: IMPUTED.into(),
            shape: vec![ni, ki],
            data: OutputData::Bool(imputed),
        },
        OutputTensor {
            name: PART_STATUS.into(),
            shape: vec![ni, pi],
            data: OutputData::Bytes(status),
        },
    ];
    for (level, data) in levels.iter().zip(radii) {
        out.push(OutputTensor {
            name: radius_name(*level),
            shape: vec![ni, ki],
            data: OutputData::Fp32(data),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(shape: Vec<i64>, data: InputData) -> InputTensor {
        InputTensor {
            name: KEYPOINTS.into(),
            datatype: "FP32".into(),
            shape,
            data,
        }
    }

    #[test]
    fn names() {
        assert_eq!(radius_name(0.5), "RADIUS_50");
        assert_eq!(radius_name(0.9), "RADIUS_90");
        assert_eq!(radius_name(0.975), "RADIUS_97_5");
    }

    #[test]
    fn keypoints_from_values_and_raw() {
        let values: Vec<f32> = (0..2 * 17 * 3).map(|i| i as f32).collect();
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let a = poses_of(
            &input(vec![2, 17, 3], InputData::Fp32(values)),
            0,
            Layout::Coco17,
        )
        .unwrap();
        let b = poses_of(
            &input(vec![2, 17, 3], InputData::Raw(raw, "raw".into())),
            0,
            Layout::Coco17,
        )
        .unwrap();
        assert_eq!(a.len(), 2);
        assert_eq!(a[1].keypoints[0], Some([51.0, 52.0, 53.0]));
        assert_eq!(
            a.iter().map(|p| &p.keypoints).collect::<Vec<_>>(),
            b.iter().map(|p| &p.keypoints).collect::<Vec<_>>()
        );
    }

    #[test]
    fn keypoints_rules() {
        let check = |t: InputTensor, field: &str, rule: &str| {
            let e = poses_of(&t, 1, Layout::Openpose18).unwrap_err().to_string();
            assert!(e.starts_with(field) && e.contains(rule), "{e}");
        };
        let mut t = input(vec![1, 18, 3], InputData::Fp32(vec![0.0; 54]));
        t.datatype = "FP64".into();
        check(t, "inputs[1].datatype", "must be FP32, got FP64");
        for shape in [vec![1, 17, 3], vec![18, 3], vec![1, 18, 2], vec![-1, 18, 3]] {
            check(
                input(shape, InputData::Fp32(vec![])),
                "inputs[1].shape",
                "[N, 18, 3]",
            );
        }
        check(
            input(vec![1, 18, 3], InputData::Fp32(vec![0.0; 53])),
            "inputs[1].data",
            "needs 54 values, got 53",
        );
        check(
            input(vec![1, 18, 3], InputData::Raw(vec![0; 3], "raw[0]".into())),
            "raw[0]",
            "needs 216 bytes",
        );
        check(
            input(vec![1, 18, 3], InputData::None),
            "inputs[1].data",
            "no data",
        );
    }

    #[test]
    fn boxes_from_values_and_raw() {
        let values = vec![1.0f32, 2.0, 3.0, 4.0, 5.5, 6.0, 7.0, 8.0];
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let t = |data| InputTensor {
            name: BBOX.into(),
            datatype: "FP32".into(),
            shape: vec![2, 4],
            data,
        };
        let want = vec![[1.0, 2.0, 3.0, 4.0], [5.5, 6.0, 7.0, 8.0]];
        assert_eq!(boxes_of(&t(InputData::Fp32(values)), 1, 2).unwrap(), want);
        assert_eq!(
            boxes_of(&t(InputData::Raw(raw, "raw[1]".into())), 1, 2).unwrap(),
            want
        );
    }

    #[test]
    fn boxes_rules() {
        let check = |t: InputTensor, poses: usize, field: &str, rule: &str| {
            let e = boxes_of(&t, 1, poses).unwrap_err().to_string();
            assert!(e.starts_with(field) && e.contains(rule), "{e}");
        };
        let t = |shape: Vec<i64>, data| InputTensor {
            name: BBOX.into(),
            datatype: "FP32".into(),
            shape,
            data,
        };
        let mut fp64 = t(vec![1, 4], InputData::Fp32(vec![0.0; 4]));
        fp64.datatype = "FP64".into();
        check(fp64, 1, "inputs[1].datatype", "BBOX must be FP32, got FP64");
        for shape in [vec![1, 4], vec![2, 5], vec![8], vec![2, 4, 1], vec![-1, 4]] {
            check(
                t(shape, InputData::Fp32(vec![])),
                2,
                "inputs[1].shape",
                "BBOX must be [N, 4] (x_min, y_min, x_max, y_max per pose) with N = KEYPOINTS' N (2)",
            );
        }
        check(
            t(vec![2, 4], InputData::Fp32(vec![0.0; 7])),
            2,
            "inputs[1].data",
            "BBOX of shape [2, 4] needs 8 values, got 7",
        );
        check(
            t(vec![2, 4], InputData::Raw(vec![0; 3], "raw[1]".into())),
            2,
            "raw[1]",
            "needs 32 bytes",
        );
        check(
            t(vec![2, 4], InputData::None),
            2,
            "inputs[1].data",
            "BBOX carries no data",
        );
    }

    #[test]
    fn raw_outputs() {
        assert_eq!(
            OutputData::Bytes(vec!["ab", ""]).to_raw(),
            vec![2, 0, 0, 0, b'a', b'b', 0, 0, 0, 0]
        );
        assert_eq!(OutputData::Bool(vec![true, false]).to_raw(), vec![1, 0]);
        assert_eq!(OutputData::Fp32(vec![1.0]).to_raw(), 1.0f32.to_le_bytes());
    }
}
