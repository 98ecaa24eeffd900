//! Small ONNX models written by the tests themselves (the protobuf messages of `onnx.proto`
//! that a graph needs, encoded with prost), in a model directory with its manifest: a
//! whole-pose part whose model reads the person box (CONTRACT section 5: the box row at the
//! end of its `features`), and the forms a server must refuse.
//!
//! The box model's `estimate` is `features · P + features · Q`: P [77, 36] passes values·mask
//! through, Q has 1 from `x_min'` to every x entry and from `y_min'` to every y entry. Every
//! missing keypoint comes out at the box's first corner (x_min, y_min), in pixels, after the
//! inverse transform; without a box (a row of zeros) at the part's origin.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

#[derive(Clone, PartialEq, prost::Message)]
struct ModelProto {
    #[prost(int64, tag = "1")]
    ir_version: i64,
    #[prost(string, tag = "2")]
    producer_name: String,
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    opset_import: Vec<OperatorSetIdProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    domain: String,
    #[prost(int64, tag = "2")]
    version: i64,
}

#[derive(Clone, PartialEq, prost::Message)]
struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    name: String,
    #[prost(message, repeated, tag = "5")]
    initializer: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    output: Vec<String>,
    #[prost(string, tag = "3")]
    name: String,
    #[prost(string, tag = "4")]
    op_type: String,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    data_type: i32,
    #[prost(float, repeated, tag = "4")]
    float_data: Vec<f32>,
    #[prost(string, tag = "8")]
    name: String,
}

#[derive(Clone, PartialEq, prost::Message)]
struct ValueInfoProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, optional, tag = "2")]
    r#type: Option<TypeProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TypeProto {
    #[prost(message, optional, tag = "1")]
    tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    elem_type: i32,
    #[prost(message, optional, tag = "2")]
    shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    dim: Vec<Dimension>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct Dimension {
    #[prost(int64, optional, tag = "1")]
    dim_value: Option<i64>,
    #[prost(string, optional, tag = "2")]
    dim_param: Option<String>,
}

/// ONNX's FLOAT element type.
const FLOAT: i32 = 1;

/// A float32 [N, width] tensor declaration.
fn batch_of(name: &str, width: i64) -> ValueInfoProto {
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: FLOAT,
                shape: Some(TensorShapeProto {
                    dim: vec![
                        Dimension {
                            dim_value: None,
                            dim_param: Some("N".into()),
                        },
                        Dimension {
                            dim_value: Some(width),
                            dim_param: None,
                        },
                    ],
                }),
            }),
        }),
    }
}

fn node(op: &str, inputs: &[&str], output: &str) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        name: format!("{op}_{output}"),
        op_type: op.into(),
    }
}

/// What the test model's file and manifest hold.
#[derive(Clone, Debug)]
pub struct BoxModel {
    /// The name of the file's one input (the contract's is `features`).
    pub file_input: &'static str,
    /// The name of the file's one output (the contract's is `estimate`).
    pub file_output: &'static str,
    /// Box columns at the end of the file's input (the contract's is 5; 0: none).
    pub file_box_width: i64,
    /// Whether the manifest declares the box in the part's features (width 2d + 5).
    pub manifest_box: bool,
    /// Whether the part is rotated about the shoulders (else the image's axes).
    pub rotate: bool,
    /// `estimate = values · mask + sqrt(box · W)`: not a number wherever the box corner lies
    /// before the part's origin (a negative normalized coordinate), finite on the server's
    /// warm-up rows (their corners are positive).
    pub sqrt_shift: bool,
}

impl Default for BoxModel {
    /// The contract's box model, rotated.
    fn default() -> Self {
        BoxModel {
            file_input: "features",
            file_output: "estimate",
            file_box_width: 5,
            manifest_box: true,
            rotate: true,
            sqrt_shift: false,
        }
    }
}

/// Vector length of the whole-pose part.
const D: usize = 36;

/// The ONNX file of `m`.
fn onnx_bytes(m: &BoxModel) -> Vec<u8> {
    use prost::Message;
    let bw = m.file_box_width as usize;
    let width = 2 * D + bw;
    let matrix = |name: &str, w: Vec<f32>| TensorProto {
        dims: vec![width as i64, D as i64],
        data_type: FLOAT,
        float_data: w,
        name: name.into(),
    };
    // P: values·mask (the first D columns) through
    let mut p = vec![0.0f32; width * D];
    for j in 0..D {
        p[j * D + j] = 1.0;
    }
    let out = m.file_output;
    let (node, initializer) = if bw > 0 {
        // Q: x_min' (the first box column) to the x entries, y_min' to the y entries
        let mut q = vec![0.0f32; width * D];
        for j in 0..D {
            q[(2 * D + usize::from(j >= D / 2)) * D + j] = 1.0;
        }
        let mut nodes = vec![
            node("MatMul", &[m.file_input, "P"], "masked"),
            node("MatMul", &[m.file_input, "Q"], "shift"),
        ];
        if m.sqrt_shift {
            nodes.push(node("Sqrt", &["shift"], "root"));
        }
        nodes.push(node(
            "Add",
            &["masked", if m.sqrt_shift { "root" } else { "shift" }],
            out,
        ));
        (nodes, vec![matrix("P", p), matrix("Q", q)])
    } else {
        (
            vec![node("MatMul", &[m.file_input, "P"], out)],
            vec![matrix("P", p)],
        )
    };
    ModelProto {
        ir_version: 8,
        producer_name: "sdr-gain tests".into(),
        graph: Some(GraphProto {
            node,
            name: "box-test".into(),
            initializer,
            input: vec![batch_of(m.file_input, width as i64)],
            output: vec![batch_of(out, D as i64)],
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 17,
        }],
    }
    .encode_to_vec()
}

/// Writes the model directory of `m` (manifest.json, pose.onnx) under the temporary
/// directory as `name` and returns it.
pub fn write_box_model(name: &str, m: &BoxModel) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sdr-gain-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("model dir");
    write_box_model_in(&dir, m);
    dir
}

/// Writes the model of `m` into `dir`.
pub fn write_box_model_in(dir: &Path, m: &BoxModel) {
    let bytes = onnx_bytes(m);
    std::fs::write(dir.join("pose.onnx"), &bytes).expect("write pose.onnx");
    let tensor = |name: &str, width: usize| serde_json::json!({"name": name, "dtype": "float32", "shape": [null, width]});
    let features = 2 * D + if m.manifest_box { 5 } else { 0 };
    let manifest = serde_json::json!({
        "schema_version": 3,
        "model": {"name": "box-test", "version": "0.0.1", "created": "test"},
        "layout": "openpose18",
        "normalization": {"mode": "observed"},
        "parts": [{
            "name": "pose", "indices": (0..18).collect::<Vec<_>>(), "anchors": [2, 5],
            "rotate": m.rotate, "span": 1.0, "min_observed": 3, "min_extent_px": 1.0,
            "file": "pose.onnx", "sha256": hex::encode(Sha256::digest(&bytes)),
            "inputs": [tensor("features", features)],
            "outputs": [tensor("estimate", D)]
        }]
    });
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).unwrap(),
    )
    .expect("write manifest.json");
}
