//! The Open Inference Protocol (KServe v2) beside the service's own API, one meaning for both
//! transports (REST in `http::oip`, gRPC `inference.GRPCInferenceService` in `grpc::oip`):
//! the model's identity and metadata, the request parameters, and one inference call that
//! goes through the same core (validation, limits, batching, metrics) as `/v1/complete`.
//! [`tensor`] converts between tensors and poses.

pub mod tensor;

use std::collections::BTreeMap;

use serde::Serialize;

use crate::{
    core::{CompleteRequest, Core, ModelInfo},
    error::Error,
    layout::Layout,
};
use tensor::{BBOX, IMPUTED, InputTensor, KEYPOINTS, OutputTensor, PART_STATUS};

/// The server's name in the server metadata.
pub const SERVER_NAME: &str = "sdr-gain";

/// The protocol extensions served: the REST binary tensor data extension.
pub const EXTENSIONS: [&str; 1] = ["binary_tensor_data"];

/// The model platform reported in the metadata: not a bare ONNX model (the service's
/// transforms run around it), so named after the service.
pub const PLATFORM: &str = "sdr-gain";

/// A request or tensor parameter value (the protocol's `InferParameter`).
#[derive(Debug, Clone, PartialEq)]
pub enum Param {
    /// `bool_param`, a JSON boolean.
    Bool(bool),
    /// `int64_param`, a JSON integer.
    Int(i64),
    /// `uint64_param`.
    Uint(u64),
    /// `double_param`, a JSON number with a fraction.
    Double(f64),
    /// `string_param`, a JSON string.
    Str(String),
    /// A JSON value of no parameter type (an array, an object, null).
    Other,
}

impl Param {
    /// As a number, if it is one or a string of one (the KServe SDK's gRPC client sends no
    /// doubles: only strings, booleans and integers).
    fn as_f64(&self) -> Option<f64> {
        match self {
            Param::Int(v) => Some(*v as f64),
            Param::Uint(v) => Some(*v as f64),
            Param::Double(v) => Some(*v),
            Param::Str(s) => s.trim().parse().ok(),
            _ => None,
        }
    }
}

/// What an inference request asks, in the protocol's terms (both transports make one).
#[derive(Debug, Clone)]
pub struct InferRequest {
    /// The request's `id`, echoed in the answer.
    pub id: String,
    /// Request parameters by name (`layout`, `min_confidence`; others are ignored: clients
    /// add their own, such as `binary_data_output`).
    pub parameters: BTreeMap<String, Param>,
    /// Input tensors.
    pub inputs: Vec<InputTensor>,
    /// Requested outputs by name (empty: all of them).
    pub outputs: Vec<String>,
}

/// The answer: the model that answered and the requested outputs, in the requested order
/// (the metadata's order when none was requested).
#[derive(Debug, Clone)]
pub struct InferAnswer {
    /// Model name.
    pub model_name: String,
    /// Model version.
    pub model_version: String,
    /// The request's id.
    pub id: String,
    /// Output tensors.
    pub outputs: Vec<OutputTensor>,
}

/// Tensor metadata.
#[derive(Debug, Clone, Serialize)]
pub struct TensorMetadata {
    /// Tensor name.
    pub name: String,
    /// OIP datatype.
    pub datatype: &'static str,
    /// Shape, -1 for a variable dimension.
    pub shape: Vec<i64>,
}

/// Model metadata (`GET /v2/models/{name}`, `ModelMetadata`).
#[derive(Debug, Clone, Serialize)]
pub struct ModelMetadata {
    /// Model name.
    pub name: String,
    /// Its one version.
    pub versions: Vec<String>,
    /// [`PLATFORM`].
    pub platform: &'static str,
    /// Input tensors.
    pub inputs: Vec<TensorMetadata>,
    /// Output tensors.
    pub outputs: Vec<TensorMetadata>,
    /// `parts` (PART_STATUS's columns), `layouts`, `default_layout`, `radius_levels`,
    /// `max_poses_per_request`, `optional_inputs` (`BBOX`: a request may leave it out) and
    /// `uses_bbox` (whether the model reads the boxes).
    pub properties: BTreeMap<String, String>,
}

/// Server metadata (`GET /v2`, `ServerMetadata`).
#[derive(Debug, Clone, Serialize)]
pub struct ServerMetadata {
    /// [`SERVER_NAME`].
    pub name: &'static str,
    /// The package version.
    pub version: &'static str,
    /// [`EXTENSIONS`].
    pub extensions: Vec<&'static str>,
}

/// The server metadata.
pub fn server_metadata() -> ServerMetadata {
    ServerMetadata {
        name: SERVER_NAME,
        version: env!("CARGO_PKG_VERSION"),
        extensions: EXTENSIONS.to_vec(),
    }
}

/// A client's value as an error message shows it: its `Debug` form, at most
/// [`SHOWN_CHARS`] characters (a message may travel as a gRPC status header, which clients
/// refuse beyond a few KiB).
pub fn shown(value: &impl std::fmt::Debug) -> String {
    shown_str(&format!("{value:?}"))
}

/// A client's string as an error message shows it: as it is, cut at [`SHOWN_CHARS`]
/// characters (see [`shown`]).
pub fn shown_str(text: &str) -> String {
    match text.char_indices().nth(SHOWN_CHARS) {
        Some((cut, _)) => format!("{}…", &text[..cut]),
        None => text.to_owned(),
    }
}

/// Characters of a client's value that an error message repeats.
pub const SHOWN_CHARS: usize = 64;

/// Checks that `name` (and `version`, when given and not empty) is the model served; the
/// error (404, NOT_FOUND) says which one is.
pub fn check_model(info: &ModelInfo, name: &str, version: Option<&str>) -> Result<(), Error> {
    if name != info.name {
        return Err(Error::ModelNotFound(format!(
            "unknown model {}; this server serves {:?} (version {:?})",
            shown(&name),
            info.name,
            info.version
        )));
    }
    match version {
        Some(v) if !v.is_empty() && v != info.version => Err(Error::ModelNotFound(format!(
            "model {} has no version {}; it has {:?}",
            shown(&name),
            shown(&v),
            info.version
        ))),
        _ => Ok(()),
    }
}

/// The radius levels of the model (empty without radii).
fn radius_levels(info: &ModelInfo) -> &[f64] {
    info.parts
        .iter()
        .map(|p| p.radius_levels.as_slice())
        .find(|l| !l.is_empty())
        .unwrap_or_default()
}

/// The output tensors the model gives, in order.
fn output_metadata(info: &ModelInfo) -> Vec<TensorMetadata> {
    let tensor = |name: String, datatype, shape: &[i64]| TensorMetadata {
        name,
        datatype,
        shape: shape.to_vec(),
    };
    let mut out = vec![
        tensor(KEYPOINTS.into(), "FP32", &[-1, -1, 3]),
        tensor(IMPUTED.into(), "BOOL", &[-1, -1]),
        tensor(PART_STATUS.into(), "BYTES", &[-1, info.parts.len() as i64]),
    ];
    for l in radius_levels(info) {
        out.push(tensor(tensor::radius_name(*l), "FP32", &[-1, -1]));
    }
    out
}

/// The model metadata of `name` (and `version`, when given).
pub fn model_metadata(
    info: &ModelInfo,
    name: &str,
    version: Option<&str>,
) -> Result<ModelMetadata, Error> {
    check_model(info, name, version)?;
    let join = |items: Vec<String>| items.join(",");
    let properties = BTreeMap::from([
        (
            "parts".to_string(),
            join(info.parts.iter().map(|p| p.name.to_string()).collect()),
        ),
        (
            "layouts".to_string(),
            join(info.layouts.iter().map(|l| l.to_string()).collect()),
        ),
        ("default_layout".to_string(), info.layout.to_string()),
        (
            "radius_levels".to_string(),
            join(radius_levels(info).iter().map(|l| l.to_string()).collect()),
        ),
        (
            "max_poses_per_request".to_string(),
            info.max_poses_per_request.to_string(),
        ),
        ("optional_inputs".to_string(), BBOX.to_string()),
        (
            "uses_bbox".to_string(),
            info.parts.iter().any(|p| p.uses_bbox).to_string(),
        ),
    ]);
    Ok(ModelMetadata {
        name: info.name.clone(),
        versions: vec![info.version.clone()],
        platform: PLATFORM,
        inputs: vec![
            TensorMetadata {
                name: KEYPOINTS.into(),
                datatype: "FP32",
                shape: vec![-1, -1, 3],
            },
            TensorMetadata {
                name: BBOX.into(),
                datatype: "FP32",
                shape: vec![-1, 4],
            },
        ],
        outputs: output_metadata(info),
        properties,
    })
}

/// The layout and the threshold from the request parameters (defaults: openpose18, 0).
fn settings(parameters: &BTreeMap<String, Param>) -> Result<(Layout, f64), Error> {
    let layout = match parameters.get("layout") {
        None => Layout::default(),
        Some(Param::Str(s)) => Layout::parse(s).ok_or_else(|| {
            Error::invalid(
                "parameters.layout",
                format!("unknown layout {s:?}; expected openpose18, coco17 or body25"),
            )
        })?,
        Some(other) => {
            return Err(Error::invalid(
                "parameters.layout",
                format!("must be a string (openpose18, coco17 or body25), got {other:?}"),
            ));
        }
    };
    let min_confidence = match parameters.get("min_confidence") {
        None => 0.0,
        Some(p) => p.as_f64().ok_or_else(|| {
            Error::invalid(
                "parameters.min_confidence",
                format!("must be a number (or a string of one), got {p:?}"),
            )
        })?,
    };
    Ok((layout, min_confidence))
}

/// The core's field names in the protocol's terms: the poses are `KEYPOINTS`
/// (`poses[i].keypoints[j][a]` is `KEYPOINTS[i][j][a]`), their boxes `BBOX`
/// (`poses[i].bbox[k]` is `BBOX[i][k]`), the threshold a parameter.
fn in_oip_terms(e: Error) -> Error {
    match e {
        Error::InvalidArgument { field, rule } => {
            let field = if field == "min_confidence" {
                "parameters.min_confidence".to_string()
            } else if let Some(rest) = field.strip_prefix("poses") {
                match rest.split_once(".bbox") {
                    Some((pose, k)) => format!("{BBOX}{pose}{k}"),
                    None => format!("{KEYPOINTS}{}", rest.replacen(".keypoints", "", 1)),
                }
            } else {
                field
            };
            Error::InvalidArgument { field, rule }
        }
        other => other,
    }
}

/// The core's request of an inference request: parameters, the input `KEYPOINTS` and the
/// optional `BBOX` (in either order), checked as the core checks `/v1/complete` (then in
/// [`Core::complete_with_deadline`]).
fn to_complete(req: &InferRequest) -> Result<CompleteRequest, Error> {
    let (layout, min_confidence) = settings(&req.parameters)?;
    let (mut keypoints, mut boxes) = (None, None);
    for (i, t) in req.inputs.iter().enumerate() {
        let slot = match t.name.as_str() {
            KEYPOINTS => &mut keypoints,
            BBOX => &mut boxes,
            _ => {
                return Err(Error::invalid(
                    format!("inputs[{i}].name"),
                    format!(
                        "unknown input {}; the model's inputs are {KEYPOINTS} and {BBOX} \
                         (optional)",
                        shown(&t.name)
                    ),
                ));
            }
        };
        if slot.replace((i, t)).is_some() {
            return Err(Error::invalid(
                format!("inputs[{i}].name"),
                format!("{} given more than once", t.name),
            ));
        }
    }
    let Some((at, input)) = keypoints else {
        return Err(Error::invalid(
            "inputs",
            format!("needs the input {KEYPOINTS} ([N, K, 3] FP32)"),
        ));
    };
    let mut poses = tensor::poses_of(input, at, layout)?;
    if let Some((at, input)) = boxes {
        let boxes = tensor::boxes_of(input, at, poses.len())?;
        for (pose, b) in poses.iter_mut().zip(boxes) {
            pose.bbox = Some(b);
        }
    }
    Ok(CompleteRequest {
        layout,
        // The confidences arrive as FP32: the threshold is compared in FP32 too, so that c =
        // 0.1 with min_confidence 0.1 is missing here as it is on /v1 (f32(0.1) > 0.1 in f64).
        min_confidence: f64::from(min_confidence as f32),
        poses,
    })
}

/// Runs an inference request on the model `name` (`version` when given) through the core,
/// as `/v1/complete` does, and answers the requested outputs.
pub async fn infer(
    core: &Core,
    name: &str,
    version: Option<&str>,
    req: &InferRequest,
    deadline: Option<std::time::Instant>,
) -> Result<InferAnswer, Error> {
    let (model_name, model_version, names, parts) = {
        let info = core.info();
        check_model(&info, name, version)?;
        let names: Vec<String> = output_metadata(&info).into_iter().map(|t| t.name).collect();
        (
            info.name.clone(),
            info.version.clone(),
            names,
            info.parts.len(),
        )
    };
    // unknown outputs are refused before the model runs
    for (i, o) in req.outputs.iter().enumerate() {
        if req.outputs[..i].contains(o) {
            return Err(Error::invalid(
                format!("outputs[{i}].name"),
                format!("{} requested more than once", shown(o)),
            ));
        }
        if !names.contains(o) {
            return Err(Error::invalid(
                format!("outputs[{i}].name"),
                format!(
                    "unknown output {}; the model's outputs are {}",
                    shown(o),
                    names.join(", ")
                ),
            ));
        }
    }
    let complete = to_complete(req).map_err(in_oip_terms)?;
    let resp = core
        .complete_with_deadline(&complete, deadline)
        .await
        .map_err(in_oip_terms)?;
    // The answer describes the model that ran, which a hot reload may have swapped in since
    // the checks above: its parts, radii and name come from the response.
    let parts = resp.poses.first().map_or(parts, |p| p.parts.0.len());
    let (model_name, model_version) = match resp.model.rsplit_once('@') {
        Some((n, v)) => (n.to_owned(), v.to_owned()),
        None => (model_name, model_version),
    };
    let mut all = tensor::outputs_of(&resp, complete.layout.len(), parts);
    let outputs = if req.outputs.is_empty() {
        all
    } else {
        let mut outputs = Vec::with_capacity(req.outputs.len());
        for (i, o) in req.outputs.iter().enumerate() {
            let Some(at) = all.iter().position(|t| &t.name == o) else {
                return Err(Error::invalid(
                    format!("outputs[{i}].name"),
                    format!("{o:?} is not an output of model {} (reloaded)", resp.model),
                ));
            };
            outputs.push(all.swap_remove(at));
        }
        outputs
    };
    Ok(InferAnswer {
        model_name,
        model_version,
        id: req.id.clone(),
        outputs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::is_observed;
    use tensor::InputData;

    #[test]
    fn the_threshold_is_compared_in_fp32_as_the_confidences_arrive() {
        // c = 0.1 with min_confidence 0.1 is missing on /v1 (c ≤ min_confidence in f64); its
        // FP32 form is 0.1000000015 and must be missing here as well, 0.11 observed.
        let k = Layout::Coco17.len();
        let mut data = vec![10.0f32; k * 3];
        data[2] = 0.1;
        data[5] = 0.11;
        let req = InferRequest {
            id: String::new(),
            parameters: [
                ("layout".to_string(), Param::Str("coco17".into())),
                ("min_confidence".to_string(), Param::Double(0.1)),
            ]
            .into(),
            inputs: vec![InputTensor {
                name: KEYPOINTS.into(),
                datatype: "FP32".into(),
                shape: vec![1, k as i64, 3],
                data: InputData::Fp32(data),
            }],
            outputs: Vec::new(),
        };
        let c = to_complete(&req).unwrap();
        let kps = &c.poses[0].keypoints;
        assert!(
            !is_observed(&kps[0], c.min_confidence),
            "c = 0.1 is missing"
        );
        assert!(
            is_observed(&kps[1], c.min_confidence),
            "c = 0.11 is observed"
        );
    }

    #[test]
    fn client_values_in_messages_are_cut_short() {
        let long = "x".repeat(10_000);
        let m = shown(&long);
        assert!(
            m.chars().count() <= SHOWN_CHARS + 1 && m.ends_with('…'),
            "{m}"
        );
        assert_eq!(shown(&"FP16"), "\"FP16\"");
        assert_eq!(shown_str("FP16"), "FP16");
        let shape = vec![1i64; 100_000];
        assert!(shown(&shape).len() < 200);
    }

    #[test]
    fn parameters() {
        let p = |pairs: &[(&str, Param)]| {
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect::<BTreeMap<_, _>>()
        };
        assert_eq!(settings(&p(&[])).unwrap(), (Layout::Openpose18, 0.0));
        assert_eq!(
            settings(&p(&[
                ("layout", Param::Str("coco17".into())),
                ("min_confidence", Param::Double(0.25)),
                ("binary_data_output", Param::Bool(true)),
            ]))
            .unwrap(),
            (Layout::Coco17, 0.25)
        );
        assert_eq!(
            settings(&p(&[("min_confidence", Param::Int(1))]))
                .unwrap()
                .1,
            1.0
        );
        assert_eq!(
            settings(&p(&[("min_confidence", Param::Str("0.5".into()))]))
                .unwrap()
                .1,
            0.5
        );
        let e = settings(&p(&[("layout", Param::Str("coco18".into()))])).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("parameters.layout: unknown layout")
        );
        let e = settings(&p(&[("min_confidence", Param::Bool(true))])).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("parameters.min_confidence: must be a number")
        );
    }

    #[test]
    fn field_names_in_oip_terms() {
        let f = |field: &str| in_oip_terms(Error::invalid(field, "r")).to_string();
        assert_eq!(f("poses[2].keypoints[5][1]"), "KEYPOINTS[2][5][1]: r");
        assert_eq!(f("poses"), "KEYPOINTS: r");
        assert_eq!(f("min_confidence"), "parameters.min_confidence: r");
        assert_eq!(f("poses[3].bbox[2]"), "BBOX[3][2]: r");
        assert_eq!(f("poses[0].bbox"), "BBOX[0]: r");
    }

    fn keypoints_input(n: usize) -> InputTensor {
        InputTensor {
            name: KEYPOINTS.into(),
            datatype: "FP32".into(),
            shape: vec![n as i64, 18, 3],
            data: InputData::Fp32(vec![10.0; n * 18 * 3]),
        }
    }

    fn bbox_input(shape: Vec<i64>, data: Vec<f32>) -> InputTensor {
        InputTensor {
            name: BBOX.into(),
            datatype: "FP32".into(),
            shape,
            data: InputData::Fp32(data),
        }
    }

    fn request(inputs: Vec<InputTensor>) -> InferRequest {
        InferRequest {
            id: String::new(),
            parameters: BTreeMap::new(),
            inputs,
            outputs: Vec::new(),
        }
    }

    #[test]
    fn bbox_gives_every_pose_its_box_in_either_order() {
        let boxes = bbox_input(vec![2, 4], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.5, 8.0]);
        for inputs in [
            vec![keypoints_input(2), boxes.clone()],
            vec![boxes.clone(), keypoints_input(2)],
        ] {
            let c = to_complete(&request(inputs)).unwrap();
            assert_eq!(c.poses.len(), 2);
            assert_eq!(c.poses[0].bbox, Some([1.0, 2.0, 3.0, 4.0]));
            assert_eq!(c.poses[1].bbox, Some([5.0, 6.0, 7.5, 8.0]));
        }
        let c = to_complete(&request(vec![keypoints_input(2)])).unwrap();
        assert!(c.poses.iter().all(|p| p.bbox.is_none()));
    }

    #[test]
    fn bbox_rules() {
        let check = |inputs: Vec<InputTensor>, needle: &str| {
            let e = to_complete(&request(inputs)).unwrap_err().to_string();
            assert!(e.starts_with(needle), "{e:?} should start with {needle:?}");
        };
        check(
            vec![keypoints_input(2), bbox_input(vec![1, 4], vec![0.0; 4])],
            "inputs[1].shape: BBOX must be [N, 4] (x_min, y_min, x_max, y_max per pose) with \
             N = KEYPOINTS' N (2), got [1, 4]",
        );
        check(
            vec![bbox_input(vec![2, 3], vec![0.0; 6]), keypoints_input(2)],
            "inputs[0].shape: BBOX must be [N, 4]",
        );
        check(
            vec![
                keypoints_input(1),
                bbox_input(vec![1, 4], vec![0.0; 4]),
                bbox_input(vec![1, 4], vec![0.0; 4]),
            ],
            "inputs[2].name: BBOX given more than once",
        );
        check(
            vec![bbox_input(vec![1, 4], vec![0.0; 4])],
            "inputs: needs the input KEYPOINTS",
        );
        check(
            vec![keypoints_input(1), keypoints_input(1)],
            "inputs[1].name: KEYPOINTS given more than once",
        );
        let mut other = keypoints_input(1);
        other.name = "BOXES".into();
        check(
            vec![keypoints_input(1), other],
            "inputs[1].name: unknown input \"BOXES\"; the model's inputs are KEYPOINTS and BBOX",
        );
        // the core's rules on a box, in the protocol's terms
        let c = to_complete(&request(vec![
            keypoints_input(2),
            bbox_input(vec![2, 4], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 5.0, 8.0]),
        ]))
        .unwrap();
        let e = in_oip_terms(crate::core::validate(&c, 10).unwrap_err()).to_string();
        assert_eq!(e, "BBOX[1]: x_max must be greater than x_min, got 5 and 5");
    }
}
