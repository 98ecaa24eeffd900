//! Shared helpers of the integration tests: [`server`] (the real server in-process, on port
//! 0, with the shipped model), [`process`] (the real binary as a child process), [`poses`]
//! (test poses, JSON and protobuf), [`clients`] (HTTP and gRPC), [`raw_grpc`] (a bare HTTP/2
//! gRPC client for malformed messages and server-side deadlines), [`metrics`] (reading the
//! server's Prometheus metrics), [`openapi`] (answers checked against `docs/openapi.json`),
//! [`onnx`] (small ONNX models written by the tests, such as one that reads the box row).
//! Each test file uses part of them.
#![allow(dead_code, unused_imports)]

pub mod clients;
pub mod metrics;
pub mod onnx;
pub mod openapi;
pub mod poses;
pub mod process;
pub mod raw_grpc;
pub mod server;

pub use clients::{channel, channel_over, fresh_connection_client, grpc_client, http_client};
pub use metrics::{metric, metric_of, metric_settles, metrics_until, scrape};
pub use poses::{PERSON18, pb_copies, pb_pose, pb_request, person18_missing, pose_json};
pub use server::{
    SHIPPED, TestConfig, TestServer, fixture_of, holding, load_model, load_model_from, model_dir,
    paper_model_dir, repo_root, start,
};
