# syntax=docker/dockerfile:1
# sdr-gain: multi-stage image (build the release binary; run on debian:bookworm-slim).
#
#   docker build -t sdr-gain .                      # CPU (default)
#   docker build -t sdr-gain:cuda --build-arg VARIANT=cuda .   # CUDA: see below
#   docker run --read-only --tmpfs /tmp -p 8080:8080 -p 50051:50051 sdr-gain
#
# podman/buildah: add `--format docker`, or the OCI image format drops HEALTHCHECK.
# scripts/test-container builds and runs this image for real (scripts/podman-setup makes podman
# work on a machine without a registry: local base images, the CA secret below).
#
# Behind a TLS-intercepting proxy, pass its CA bundle as a build secret (optional; without it
# the image's own CA certificates are used):
#   docker build --secret id=cacert,src=/etc/ssl/certs/ca-certificates.crt -t sdr-gain .
#
# Architecture-neutral: the Rust image and debian:bookworm-slim are multi-arch, and the ONNX
# Runtime wheel is the one pip picks for the build machine (x86_64 or aarch64).
#
# In the image:
#   /usr/local/bin/sdr-gain                         the server (`sdr-gain serve --help`)
#   /usr/local/lib/onnxruntime/                     ONNX Runtime from the onnxruntime wheel
#   /opt/sdr-gain/models/sdr-gain-coco              the shipped model (SDR_GAIN_MODEL_DIR);
#       replace it with a volume: -v /srv/my-model:/opt/sdr-gain/models/sdr-gain-coco:ro
#       (or mount elsewhere and set SDR_GAIN_MODEL_DIR)
#   /opt/sdr-gain/models/sdr-gain-coco-wide         its `wide` profile (the same recipe 256 wide: a
#       little more accurate, 1.6x the CPU a pose): -e SDR_GAIN_MODEL_DIR=/opt/sdr-gain/models/sdr-gain-coco-wide
# Every flag is an SDR_GAIN_* environment variable (README, "Configuration").
# Read-only root filesystem: works (tested with and without a tmpfs). The only write is ONNX
# Runtime's ~/.cache with HOME=/tmp, which it skips when it cannot write; give it a tmpfs at
# /tmp (`--tmpfs /tmp`; podman --read-only does this by default) to keep it.
#
# CUDA variant (--build-arg VARIANT=cuda): builds with `--features cuda`, takes the libraries
# from the onnxruntime-gpu wheel (CUDA 13 / cuDNN 9 providers) and sets SDR_GAIN_PROVIDER=cuda.
# The CUDA and cuDNN runtime libraries themselves are not in the image: run on a base that has
# them (--build-arg RUNTIME_IMAGE=<a CUDA 13 + cuDNN 9 runtime image>) or mount them with the
# NVIDIA container toolkit. Start-up fails loudly if CUDA cannot load (no CPU fallback).

# The toolchain of rust-toolchain.toml (scripts/lint checks that they agree).
ARG RUST_VERSION=1.95.0
ARG RUST_IMAGE=docker.io/library/rust:${RUST_VERSION}-slim-bookworm
ARG RUNTIME_IMAGE=docker.io/library/debian:bookworm-slim
ARG VARIANT=cpu
ARG ORT_VERSION=1.31.1

# ---- ONNX Runtime shared library from the PyPI wheel (same pin as trainer/requirements.lock)
FROM docker.io/library/debian:bookworm-slim AS ort
ARG VARIANT
ARG ORT_VERSION
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates python3-pip \
 && rm -rf /var/lib/apt/lists/*
RUN --mount=type=secret,id=cacert,target=/run/secrets/cacert \
    set -eu; \
    if [ -s /run/secrets/cacert ]; then export PIP_CERT=/run/secrets/cacert; fi; \
    case "$VARIANT" in cpu) pkg=onnxruntime;; cuda) pkg=onnxruntime-gpu;; \
      *) echo "VARIANT must be cpu or cuda, got $VARIANT" >&2; exit 1;; esac; \
    python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
      --dest /tmp/wheel "$pkg==$ORT_VERSION"; \
    python3 -m zipfile -e /tmp/wheel/*.whl /tmp/ort; \
    mkdir -p /out; \
    cp -a /tmp/ort/onnxruntime/capi/libonnxruntime.so.* /out/; \
    cp -a /tmp/ort/onnxruntime/capi/libonnxruntime_providers_*.so /out/ 2>/dev/null || true; \
    if [ "$VARIANT" = cpu ]; then rm -f /out/libonnxruntime_providers_*.so; fi; \
    test -f "/out/libonnxruntime.so.$ORT_VERSION"; \
    ls -l /out; rm -rf /tmp/wheel /tmp/ort

# ---- the release binary
FROM ${RUST_IMAGE} AS build
ARG VARIANT
WORKDIR /src
# The whole workspace is copied (cargo reads every member's manifest), only the server built.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY docs/openapi.json docs/openapi.json
COPY src src
COPY benches benches
COPY loadgen loadgen
RUN --mount=type=secret,id=cacert,target=/run/secrets/cacert \
    --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    set -eu; \
    if [ -s /run/secrets/cacert ]; then export CARGO_HTTP_CAINFO=/run/secrets/cacert; fi; \
    features=; if [ "$VARIANT" = cuda ]; then features="--features cuda"; fi; \
    cargo build --release --locked --package sdr-gain --bin sdr-gain $features; \
    cp target/release/sdr-gain /usr/local/bin/sdr-gain

# ---- runtime
FROM ${RUNTIME_IMAGE}
ARG VARIANT
ARG ORT_VERSION
RUN apt-get update \
 && apt-get install -y --no-install-recommends tini libstdc++6 libgcc-s1 \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/* /var/log/apt /var/log/dpkg.log \
 && useradd --uid 10001 --user-group --home-dir /tmp --no-create-home \
      --shell /usr/sbin/nologin sdr-gain
COPY --from=ort /out/ /usr/local/lib/onnxruntime/
COPY --from=build /usr/local/bin/sdr-gain /usr/local/bin/sdr-gain
COPY models/sdr-gain-coco/ /opt/sdr-gain/models/sdr-gain-coco/
COPY models/sdr-gain-coco-wide/ /opt/sdr-gain/models/sdr-gain-coco-wide/
ENV HOME=/tmp \
    SDR_GAIN_MODEL_DIR=/opt/sdr-gain/models/sdr-gain-coco \
    SDR_GAIN_ORT_LIBRARY=/usr/local/lib/onnxruntime/libonnxruntime.so.${ORT_VERSION} \
    SDR_GAIN_PROVIDER=${VARIANT} \
    SDR_GAIN_HTTP_ADDR=0.0.0.0:8080 \
    SDR_GAIN_GRPC_ADDR=0.0.0.0:50051 \
    SDR_GAIN_LOG_FORMAT=json
WORKDIR /opt/sdr-gain
USER 10001:10001
EXPOSE 8080 50051
STOPSIGNAL SIGTERM
# `sdr-gain health` reads SDR_GAIN_HTTP_ADDR and exits 0 when /readyz answers 200 (no curl needed).
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["/usr/local/bin/sdr-gain", "health"]
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/sdr-gain"]
CMD ["serve"]
