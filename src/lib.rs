//! sdr-gain: completes the occluded keypoints of pedestrian poses (SDR-GAIN generators),
//! served over HTTP/JSON and gRPC from batched ONNX Runtime inference.
//!
//! Architecture, one behaviour per module:
//! [`layout`] (layouts and conversions), [`transforms`] (the preprocessing contract, f64),
//! [`manifest`] (model manifest and digests), [`model`] (ONNX Runtime sessions),
//! [`batcher`] (bounded queue and inference threads), [`core`] (the shared inference core),
//! [`http`] and [`grpc`] (the front ends, one folder each), [`oip`] (the Open Inference
//! Protocol's meaning, which both front ends serve beside the service's own API), [`json`]
//! (the JSON request parser of the HTTP API, the `complete` command, the load generator and
//! the fuzz targets),
//! [`request_id`], [`metrics`], [`error`] (one mapping of errors to protocol codes and
//! metrics outcomes), [`config`] (flags and environment), [`commands`] (the binary's
//! commands), [`server`] (run and drain),
//! [`telemetry`] (optional OpenTelemetry traces).

#![warn(missing_docs)]

pub mod auth;
pub mod batcher;
pub mod commands;
pub mod config;
pub mod connections;
pub mod core;
pub mod error;
pub mod grpc;
pub mod http;
pub mod json;
pub mod layout;
pub mod manifest;
pub mod metrics;
pub mod model;
pub mod oip;
pub mod reload;
pub mod request_id;
pub mod server;
pub mod telemetry;
pub mod tls;
pub mod transforms;

pub use crate::core::{CompleteRequest, CompleteResponse, Core, CoreConfig};
pub use crate::error::{Error, StartupError};
pub use crate::metrics::Metrics;
pub use crate::model::{Model, ModelOptions, Provider};
