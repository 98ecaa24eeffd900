# KServe runtime for the sdr-gain image: `kubectl apply -f deploy/kubernetes/kserve/` in a
# namespace with KServe installed (checked against KServe v0.20.0's CRDs by scripts/test-deploy).
# Set `image:` to the image you pushed (README, "Container"). Standard (raw Deployment) mode: the
# InferenceService asks for it, since the server listens on two ports (HTTP 8080, gRPC 50051) and
# KServe's route goes to the first one, HTTP: the service's own API (/v1/complete, /v1/openpose,
# /v1/models, /readyz, /metrics, ...). For gRPC inside the cluster, the container's 50051 is
# reachable on the predictor pods, or use the plain Deployment + Service one folder up.
apiVersion: serving.kserve.io/v1alpha1
kind: ServingRuntime
metadata:
  name: sdr-gain
  labels:
    app.kubernetes.io/name: sdr-gain
spec:
  annotations:
    # KServe sets the prometheus.io/* scrape annotations of the pods from these.
    prometheus.kserve.io/port: "8080"
    prometheus.kserve.io/path: /metrics
  # KServe's Open Inference Protocol (REST /v2 and gRPC inference.GRPCInferenceService), which
  # the server speaks beside its own API; not KServe's v1 (TensorFlow-Serving style) protocol.
  protocolVersions:
    - v2
    - grpc-v2
  supportedModelFormats:
    - name: sdr-gain
      version: "2"
      autoSelect: true
  containers:
    - name: kserve-container
      image: sdr-gain:latest
      imagePullPolicy: IfNotPresent
      args: ["serve"]
      env:
        # The image's model; with a storageUri in the InferenceService, KServe puts the model
        # directory (manifest.json + ONNX files) in /mnt/models: set SDR_GAIN_MODEL_DIR to it
        # there (the InferenceService's `env`).
        - name: SDR_GAIN_MODEL_DIR
          value: /opt/sdr-gain/models/sdr-gain-coco
        - name: SDR_GAIN_HTTP_ADDR
          value: 0.0.0.0:8080
        - name: SDR_GAIN_GRPC_ADDR
          value: 0.0.0.0:50051
        - name: SDR_GAIN_DRAIN_TIMEOUT_MS
          value: "10000"
        - name: SDR_GAIN_INFERENCE_THREADS
          value: "2"
        - name: SDR_GAIN_LOG_FORMAT
          value: json
      ports:
        - name: http1
          containerPort: 8080
          protocol: TCP
        - name: grpc
          containerPort: 50051
          protocol: TCP
      readinessProbe:
        httpGet:
          path: /readyz
          port: 8080
        periodSeconds: 5
        failureThreshold: 2
      livenessProbe:
        httpGet:
          path: /healthz
          port: 8080
        periodSeconds: 10
        failureThreshold: 3
      resources:
        requests:
          cpu: 500m
          memory: 128Mi
        limits:
          cpu: "2"
          memory: 512Mi
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        allowPrivilegeEscalation: false
        readOnlyRootFilesystem: true
        capabilities:
          drop: ["ALL"]
      volumeMounts:
        - name: tmp
          mountPath: /tmp
  volumes:
    - name: tmp
      emptyDir:
        medium: Memory
        sizeLimit: 64Mi
