# Shared by scripts/bench-load and scripts/soak (sourced, not run): builds the release
# binaries, starts the real server on the shipped model, measures its start-up, reads its
# memory, and stops it again on exit, failure included.
#
# Ports: BENCH_HTTP_PORT (18080) and BENCH_GRPC_PORT (18051) on 127.0.0.1; the run stops if
# either is taken. The model: BENCH_MODEL_DIR (models/sdr-gain-coco; e.g. the wide profile,
# models/sdr-gain-coco-wide). Extra `sdr-gain serve` flags: BENCH_SERVER_ARGS (e.g.
# "--inference-threads 2"). Results go to BENCH_OUT (target/bench).

BENCH_HTTP_PORT=${BENCH_HTTP_PORT:-18080}
BENCH_GRPC_PORT=${BENCH_GRPC_PORT:-18051}
BENCH_OUT=${BENCH_OUT:-target/bench}
BENCH_MODEL_DIR=${BENCH_MODEL_DIR:-models/sdr-gain-coco}
BENCH_SERVER_ARGS=${BENCH_SERVER_ARGS:-}
SERVER_PID=""
LOAD=target/release/sdr-gain-load

# ONNX Runtime for the server, found the way the server finds it (scripts/setup otherwise).
bench_ensure_ort() {
  shopt -s nullglob
  local libs=(.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.*)
  shopt -u nullglob
  if [ ${#libs[@]} -eq 0 ] && [ -z "${ORT_DYLIB_PATH:-}" ] && [ -z "${SDR_GAIN_ORT_LIBRARY:-}" ]; then
    echo "== ONNX Runtime not found (./.venv, ORT_DYLIB_PATH, SDR_GAIN_ORT_LIBRARY): scripts/setup"
    scripts/setup
  fi
  if [ ! -f models/sdr-gain-coco/manifest.json ]; then
    echo "$0: models/sdr-gain-coco/manifest.json is missing (the shipped model)" >&2
    exit 1
  fi
}

bench_build() {
  echo "== cargo build --release --locked (sdr-gain, sdr-gain-load)"
  cargo build --release --locked --quiet --bin sdr-gain --bin sdr-gain-load
}

# Whether something accepts connections on 127.0.0.1:$1.
bench_port_taken() {
  (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null
}

# One GET /readyz with bash's own TCP (no process to start per probe): 0 on a 200.
bench_probe_ready() {
  (
    exec 3<>"/dev/tcp/127.0.0.1/$BENCH_HTTP_PORT"
    printf 'GET /readyz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n' >&3
    IFS= read -r -t 10 line <&3
    [[ $line == "HTTP/1.1 200"* ]]
  ) 2>/dev/null
}

bench_now_ns() { date +%s%N; }

# Stops the server (SIGTERM, then waits for its drain); safe to call twice.
bench_stop_server() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  SERVER_PID=""
}

# Starts the server, waits for the first 200 on /readyz and sets SERVER_PID and
# STARTUP_MS (spawn to first 200, polled every ~5 ms).
bench_start_server() {
  for port in "$BENCH_HTTP_PORT" "$BENCH_GRPC_PORT"; do
    if bench_port_taken "$port"; then
      echo "$0: 127.0.0.1:$port is already in use; set BENCH_HTTP_PORT / BENCH_GRPC_PORT" >&2
      exit 1
    fi
  done
  mkdir -p "$BENCH_OUT"
  trap bench_stop_server EXIT
  trap 'bench_stop_server; exit 130' INT TERM
  local started
  started=$(bench_now_ns)
  # shellcheck disable=SC2086 # BENCH_SERVER_ARGS is a list of flags
  target/release/sdr-gain serve \
    --model-dir "$BENCH_MODEL_DIR" \
    --http-addr "127.0.0.1:$BENCH_HTTP_PORT" \
    --grpc-addr "127.0.0.1:$BENCH_GRPC_PORT" \
    $BENCH_SERVER_ARGS >"$BENCH_OUT/server.log" 2>&1 &
  SERVER_PID=$!
  local deadline=$((started + 60 * 1000000000))
  until bench_probe_ready; do
    if ! kill -0 "$SERVER_PID" 2>/dev/null; then
      echo "$0: the server exited during start-up; $BENCH_OUT/server.log:" >&2
      tail -n 20 "$BENCH_OUT/server.log" >&2
      SERVER_PID=""
      exit 1
    fi
    if [ "$(bench_now_ns)" -gt "$deadline" ]; then
      echo "$0: the server was not ready within 60 s; $BENCH_OUT/server.log:" >&2
      tail -n 20 "$BENCH_OUT/server.log" >&2
      exit 1
    fi
    sleep 0.005
  done
  STARTUP_MS=$(( ($(bench_now_ns) - started) / 1000000 ))
  echo "== server pid $SERVER_PID ready on :$BENCH_HTTP_PORT (HTTP) and :$BENCH_GRPC_PORT (gRPC) after $STARTUP_MS ms"
}

# The server's resident memory in MiB (VmRSS).
bench_rss_mib() {
  awk '/^VmRSS:/ { printf "%.1f", $2 / 1024 }' "/proc/$SERVER_PID/status"
}

# A value from a JSON report: jq if present, else python3 (outside the measured path).
# Usage: bench_json FILE .a.b   (prints null when absent)
bench_json() {
  if command -v jq >/dev/null 2>&1; then
    jq -r "$2 // \"null\"" "$1"
  else
    python3 - "$1" "$2" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
for k in sys.argv[2].strip(".").split("."):
    v = v.get(k) if isinstance(v, dict) else None
print("null" if v is None else v)
PY
  fi
}

# oha, the third-party HTTP load generator the wire-gap comparison also uses (so the figures
# do not rest on sdr-gain-load alone): this exact version, built from crates.io into
# target/tools once (its default features: it does not build without TLS). 1.17.0 does not
# install with --locked (its lock names an actix-web release the registry no longer has). Sets OHA.
OHA_VERSION=1.16.0
OHA=target/tools/bin/oha
bench_ensure_oha() {
  if [ ! -x "$OHA" ] || [ "$("$OHA" --version 2>/dev/null | awk '{print $2}')" != "$OHA_VERSION" ]; then
    echo "== cargo install oha $OHA_VERSION (once, into target/tools)"
    cargo install --quiet --locked oha --version "=$OHA_VERSION" --root target/tools \
      --target-dir target/tools-build
  fi
}
