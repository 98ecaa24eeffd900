# The shipped model (in the image) behind KServe, on the `sdr-gain` ServingRuntime beside this
# file. Once ready: `kubectl get inferenceservice sdr-gain` gives its URL; POST /v1/complete there
# (README, "Quick start: operator"). Your own model: add
#   storageUri: pvc://<claim>/<dir>      (a directory with manifest.json and the ONNX files)
#   env: [{name: SDR_GAIN_MODEL_DIR, value: /mnt/models}]
# to `model` below.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: sdr-gain
  labels:
    app.kubernetes.io/name: sdr-gain
  annotations:
    serving.kserve.io/deploymentMode: Standard   # KServe < 0.15: RawDeployment
    serving.kserve.io/enable-prometheus-scraping: "true"
spec:
  predictor:
    minReplicas: 2
    maxReplicas: 4
    terminationGracePeriodSeconds: 15            # > SDR_GAIN_DRAIN_TIMEOUT_MS
    automountServiceAccountToken: false
    securityContext:
      runAsNonRoot: true
      seccompProfile:
        type: RuntimeDefault
    model:
      runtime: sdr-gain
      protocolVersion: v2                        # the Open Inference Protocol (REST /v2)
      modelFormat:
        name: sdr-gain
        version: "2"
