# One vehicle compute node: `docker compose up -d` (or `podman-compose up -d`).
# Ports: HTTP API + health on 8080, gRPC on 50051, Prometheus /metrics alone on 9090.
# Every SDR_GAIN_* variable is a `sdr-gain serve` flag (README, "Configuration").
# Host side overridable (compose variables, e.g. from a .env file): SDR_GAIN_IMAGE, and the
# published ports SDR_GAIN_HTTP_PORT / SDR_GAIN_GRPC_PORT / SDR_GAIN_METRICS_PORT; the defaults
# are the deployment. scripts/test-compose brings this file up for real (podman-compose).
name: sdr-gain
services:
  sdr-gain:
    build:
      context: .
      args:
        VARIANT: cpu            # cuda: see the Dockerfile header
      # behind a TLS-intercepting proxy: uncomment (and the top-level `secrets:` below)
      # secrets: [cacert]
    image: ${SDR_GAIN_IMAGE:-sdr-gain:latest}
    restart: unless-stopped
    init: false                 # the image's entrypoint is tini already
    read_only: true
    tmpfs:
      - /tmp:size=64m,mode=1777 # HOME=/tmp: ONNX Runtime's ~/.cache
    cap_drop: [ALL]
    security_opt: [no-new-privileges:true]
    stop_signal: SIGTERM
    stop_grace_period: 15s      # > SDR_GAIN_DRAIN_TIMEOUT_MS
    environment:
      SDR_GAIN_HTTP_ADDR: 0.0.0.0:8080
      SDR_GAIN_GRPC_ADDR: 0.0.0.0:50051
      SDR_GAIN_METRICS_ADDR: 0.0.0.0:9090
      SDR_GAIN_DRAIN_TIMEOUT_MS: "10000"
      SDR_GAIN_INFERENCE_THREADS: "2"
      SDR_GAIN_INTRA_OP_THREADS: "1"
      SDR_GAIN_LOG_FORMAT: json
    ports:
      - "${SDR_GAIN_HTTP_PORT:-8080}:8080"
      - "${SDR_GAIN_GRPC_PORT:-50051}:50051"
      - "${SDR_GAIN_METRICS_PORT:-9090}:9090"
    # another model: mount it over the shipped one
    # volumes:
    #   - /srv/models/sdr-gain-coco:/opt/sdr-gain/models/sdr-gain-coco:ro
    healthcheck:
      test: ["CMD", "/usr/local/bin/sdr-gain", "health"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 512M
        reservations:
          memory: 128M
    ulimits:
      nofile: {soft: 20000, hard: 20000}
# secrets:
#   cacert:
#     file: /etc/ssl/certs/ca-certificates.crt
