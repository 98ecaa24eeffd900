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
            .file_descriptor_set_path(out.join(descriptor))
            .compile_with_config(config, &[proto], &[include])?;
    }
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
