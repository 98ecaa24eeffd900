//! Generates the gRPC code for `proto/sdrgain/v1/sdrgain.proto` and for the vendored Open
//! Inference Protocol (`proto/vendor/kserve/open_inference_grpc.proto`, package `inference`)
//! with the vendored `protoc` (no system protoc needed), plus the descriptor sets that server
//! reflection serves.

use std::{env, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    let out = PathBuf::from(env::var("OUT_DIR")?);
    for (proto, include, descriptor) in [
        (
            "proto/sdrgain/v1/sdrgain.proto",
            "proto",
            "sdrgain_descriptor.bin",
        ),
        (
            "proto/vendor/kserve/open_inference_grpc.proto",
            "proto/vendor/kserve",
            "inference_descriptor.bin",
        ),
    ] {
        let mut config = tonic_prost_build::Config::new();
        config.protoc_executable(protoc.clone());
        tonic_prost_build::configure()
            // src/grpc/codec.rs: decodes from one slice, encodes into a Vec (tonic's default
            // codec goes through its frame buffers one varint at a time).
            .codec_path("crate::grpc::codec::SliceCodec")
            // sdrgain.v1's server is generated below, with its own answer types
            .build_server(!proto.starts_with("proto/sdrgain"))
            .file_descriptor_set_path(out.join(descriptor))
            .compile_with_config(config, &[proto], &[include])?;
    }
    // The sdrgain.v1 server alone: every message is the generated one above (`grpc::pb`)
    // except the two answers, which the server writes straight from the core's response
    // (src/grpc/answer.rs); clients decode them as the generated messages.
    let server = out.join("server");
    std::fs::create_dir_all(&server)?;
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc);
    tonic_prost_build::configure()
        .codec_path("crate::grpc::codec::SliceCodec")
        .build_client(false)
        .extern_path(".sdrgain.v1", "crate::grpc::pb")
        .extern_path(
            ".sdrgain.v1.CompleteResponse",
            "crate::grpc::answer::Answer",
        )
        .extern_path(
            ".sdrgain.v1.CompleteStreamResponse",
            "crate::grpc::answer::StreamAnswer",
        )
        .out_dir(&server)
        .compile_with_config(config, &["proto/sdrgain/v1/sdrgain.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
