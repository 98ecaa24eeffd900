//! The Open Inference Protocol over gRPC: `inference.GRPCInferenceService` of the vendored
//! `proto/vendor/kserve/open_inference_grpc.proto`. The meaning is `crate::oip`'s; here only
//! the protobuf forms. Inputs come as typed `fp32_contents` or as `raw_input_contents`;
//! outputs always go as `raw_output_contents` (what Triton answers, and what its and KServe's
//! clients read).

use std::{collections::BTreeMap, time::Instant};

use tonic::{Request, Response, Status};
use tracing::Instrument;

use super::{answered, call_span, deadline_of, edge, failed, id_of, traced_err, traced_ok};
use crate::{
    core::Core,
    error::Error,
    metrics::RouteMetrics,
    oip::{
        self, InferRequest, Param,
        tensor::{InputData, InputTensor},
    },
};

/// Generated protobuf types and service stubs for `inference` (the Open Inference Protocol).
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("inference");

    /// Encoded descriptor set of `inference`, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("inference_descriptor");
}

use pb::grpc_inference_service_server::{GrpcInferenceService, GrpcInferenceServiceServer};

/// The fully qualified service name.
pub const SERVICE_NAME: &str = "inference.GRPCInferenceService";

/// The methods, as route labels of the metrics (`inference.GRPCInferenceService/ModelInfer`).
pub const METHODS: [&str; 6] = [
    "inference.GRPCInferenceService/ServerLive",
    "inference.GRPCInferenceService/ServerReady",
    "inference.GRPCInferenceService/ModelReady",
    "inference.GRPCInferenceService/ServerMetadata",
    "inference.GRPCInferenceService/ModelMetadata",
    "inference.GRPCInferenceService/ModelInfer",
];

/// The methods' request paths, [`METHODS`] order: the edge accounts for a call refused before
/// its handler (no accepted token, a message that cannot be decoded) by them.
pub const PATHS: [&str; 6] = [
    "/inference.GRPCInferenceService/ServerLive",
    "/inference.GRPCInferenceService/ServerReady",
    "/inference.GRPCInferenceService/ModelReady",
    "/inference.GRPCInferenceService/ServerMetadata",
    "/inference.GRPCInferenceService/ModelMetadata",
    "/inference.GRPCInferenceService/ModelInfer",
];

/// The protocol's health methods (health routes for authentication, as `/v2/health/*`).
pub const HEALTH_PATHS: [&str; 2] = [PATHS[0], PATHS[1]];

/// The `GRPCInferenceService` service.
#[derive(Clone)]
pub struct OipService {
    /// The inference core.
    core: Core,
    /// Metrics per method, [`METHODS`] order.
    routes: [RouteMetrics; 6],
}

impl OipService {
    /// A service on `core`.
    pub fn new(core: Core) -> OipService {
        let routes = METHODS.map(|m| core.metrics().route("grpc", m));
        OipService { core, routes }
    }

    /// Every method's path and metrics, for the edge's accounting of refused calls.
    pub fn edge_routes(&self) -> impl Iterator<Item = (&'static str, RouteMetrics)> + '_ {
        PATHS.into_iter().zip(self.routes.iter().cloned())
    }

    /// The tonic server, with the message size limits of the service's own API.
    pub fn into_server(
        self,
        max_request_bytes: usize,
        max_response_bytes: usize,
    ) -> GrpcInferenceServiceServer<OipService> {
        GrpcInferenceServiceServer::new(self)
            .max_decoding_message_size(max_request_bytes)
            .max_encoding_message_size(max_response_bytes)
    }

    /// Runs one call of method `m` ([`METHODS`] index): a span with its request id, the
    /// outcome recorded, the error logged and answered as its gRPC status.
    async fn call<T, R, F>(
        &self,
        m: usize,
        request: Request<T>,
        f: F,
    ) -> Result<Response<R>, Status>
    where
        F: AsyncFnOnce(Request<T>) -> Result<R, Error>,
    {
        let started = Instant::now();
        edge::Reached::mark(request.extensions());
        let id = id_of(&request);
        // the same server span as the service's own methods (caller's traceparent, outcome)
        let method = METHODS[m].rsplit('/').next().unwrap_or(METHODS[m]);
        let span = call_span(&request, &id, SERVICE_NAME, method);
        let result = f(request).instrument(span.clone()).await;
        let metrics = &self.routes[m];
        match result {
            Ok(r) => {
                answered(metrics, started);
                let mut response = Response::new(r);
                traced_ok(&span, &mut response);
                Ok(response)
            }
            Err(e) => {
                span.in_scope(|| failed(metrics, started, &e));
                Err(traced_err(&span, e))
            }
        }
    }
}

/// A protocol parameter from protobuf.
fn param(p: &pb::InferParameter) -> Param {
    use pb::infer_parameter::ParameterChoice as C;
    match &p.parameter_choice {
        Some(C::BoolParam(b)) => Param::Bool(*b),
        Some(C::Int64Param(i)) => Param::Int(*i),
        Some(C::Uint64Param(u)) => Param::Uint(*u),
        Some(C::DoubleParam(d)) => Param::Double(*d),
        Some(C::StringParam(s)) => Param::Str(s.clone()),
        None => Param::Other,
    }
}

/// The protocol's request from protobuf: each input's data from `raw_input_contents` (when
/// given, one per input) or from its typed `fp32_contents`.
fn from_pb(req: pb::ModelInferRequest) -> Result<InferRequest, Error> {
    let raw = req.raw_input_contents;
    if !raw.is_empty() && raw.len() != req.inputs.len() {
        return Err(Error::invalid(
            "raw_input_contents",
            format!(
                "has {} entries for {} inputs; give one per input, or none",
                raw.len(),
                req.inputs.len()
            ),
        ));
    }
    let mut raw = raw.into_iter();
    let inputs = req
        .inputs
        .into_iter()
        .enumerate()
        .map(|(i, t)| {
            let data = match raw.next() {
                Some(bytes) => InputData::Raw(bytes, format!("raw_input_contents[{i}]")),
                None => InputData::Fp32(t.contents.map(|c| c.fp32_contents).unwrap_or_default()),
            };
            InputTensor {
                name: t.name,
                datatype: t.datatype,
                shape: t.shape,
                data,
            }
        })
        .collect();
    Ok(InferRequest {
        id: req.id,
        parameters: req
            .parameters
            .iter()
            .map(|(k, v)| (k.clone(), param(v)))
            .collect::<BTreeMap<_, _>>(),
        inputs,
        outputs: req.outputs.into_iter().map(|o| o.name).collect(),
    })
}

/// The answer in protobuf, every output's data in `raw_output_contents`.
fn to_pb(answer: oip::InferAnswer) -> pb::ModelInferResponse {
    let raw = answer.outputs.iter().map(|t| t.data.to_raw()).collect();
    pb::ModelInferResponse {
        model_name: answer.model_name,
        model_version: answer.model_version,
        id: answer.id,
        parameters: Default::default(),
        outputs: answer
            .outputs
            .into_iter()
            .map(|t| pb::model_infer_response::InferOutputTensor {
                name: t.name,
                datatype: t.data.datatype().to_string(),
                shape: t.shape,
                parameters: Default::default(),
                contents: None,
            })
            .collect(),
        raw_output_contents: raw,
    }
}

fn metadata_pb(m: oip::ModelMetadata) -> pb::ModelMetadataResponse {
    let tensors = |ts: Vec<oip::TensorMetadata>| {
        ts.into_iter()
            .map(|t| pb::model_metadata_response::TensorMetadata {
                name: t.name,
                datatype: t.datatype.to_string(),
                shape: t.shape,
            })
            .collect()
    };
    pb::ModelMetadataResponse {
        name: m.name,
        versions: m.versions,
        platform: m.platform.to_string(),
        inputs: tensors(m.inputs),
        outputs: tensors(m.outputs),
        properties: m.properties.into_iter().collect(),
    }
}

#[tonic::async_trait]
impl GrpcInferenceService for OipService {
    async fn server_live(
        &self,
        request: Request<pb::ServerLiveRequest>,
    ) -> Result<Response<pb::ServerLiveResponse>, Status> {
        self.call(0, request, async |_| {
            Ok(pb::ServerLiveResponse { live: true })
        })
        .await
    }

    async fn server_ready(
        &self,
        request: Request<pb::ServerReadyRequest>,
    ) -> Result<Response<pb::ServerReadyResponse>, Status> {
        let ready = self.core.is_ready();
        self.call(1, request, async |_| Ok(pb::ServerReadyResponse { ready }))
            .await
    }

    async fn model_ready(
        &self,
        request: Request<pb::ModelReadyRequest>,
    ) -> Result<Response<pb::ModelReadyResponse>, Status> {
        self.call(2, request, async |r| {
            let r = r.into_inner();
            oip::check_model(&self.core.info(), &r.name, Some(&r.version))?;
            Ok(pb::ModelReadyResponse {
                ready: self.core.is_ready(),
            })
        })
        .await
    }

    async fn server_metadata(
        &self,
        request: Request<pb::ServerMetadataRequest>,
    ) -> Result<Response<pb::ServerMetadataResponse>, Status> {
        self.call(3, request, async |_| {
            let m = oip::server_metadata();
            Ok(pb::ServerMetadataResponse {
                name: m.name.to_string(),
                version: m.version.to_string(),
                extensions: m.extensions.iter().map(|e| e.to_string()).collect(),
            })
        })
        .await
    }

    async fn model_metadata(
        &self,
        request: Request<pb::ModelMetadataRequest>,
    ) -> Result<Response<pb::ModelMetadataResponse>, Status> {
        self.call(4, request, async |r| {
            let r = r.into_inner();
            oip::model_metadata(&self.core.info(), &r.name, Some(&r.version)).map(metadata_pb)
        })
        .await
    }

    async fn model_infer(
        &self,
        request: Request<pb::ModelInferRequest>,
    ) -> Result<Response<pb::ModelInferResponse>, Status> {
        let deadline = deadline_of(&request);
        self.call(5, request, async |r| {
            let req = r.into_inner();
            let (name, version) = (req.model_name.clone(), req.model_version.clone());
            let req = from_pb(req)?;
            oip::infer(&self.core, &name, Some(&version), &req, deadline)
                .await
                .map(to_pb)
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_the_methods() {
        for (path, method) in PATHS.iter().zip(METHODS) {
            assert_eq!(path.strip_prefix('/'), Some(method));
        }
    }

    #[test]
    fn raw_contents_one_per_input() {
        let input = pb::model_infer_request::InferInputTensor {
            name: "KEYPOINTS".into(),
            datatype: "FP32".into(),
            shape: vec![1],
            parameters: Default::default(),
            contents: None,
        };
        let mut req = pb::ModelInferRequest {
            inputs: vec![input],
            raw_input_contents: vec![vec![0; 4], vec![0; 4]],
            ..Default::default()
        };
        let e = from_pb(req.clone()).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("raw_input_contents: has 2 entries for 1 inputs")
        );
        req.raw_input_contents.pop();
        let r = from_pb(req).unwrap();
        assert_eq!(
            r.inputs[0].data,
            InputData::Raw(vec![0; 4], "raw_input_contents[0]".into())
        );
    }
}
