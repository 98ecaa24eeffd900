# sdr-gain on Kubernetes: `kubectl apply -k deploy/kubernetes/` (this Deployment, its Service and
# PodDisruptionBudget). Build and push the image first (README, "Container") and set `image:`
# below to it (or `kustomize edit set image sdr-gain=REGISTRY/sdr-gain:TAG`).
# The settings are compose.yaml's: read-only root filesystem with a 64 MiB tmpfs at /tmp
# (HOME=/tmp), non-root (the image's uid 10001), no capabilities, 2 CPUs / 512 MiB, two inference
# threads, JSON logs, /metrics alone on 9090. Every SDR_GAIN_* variable is a `sdr-gain serve`
# flag (README, "Configuration"). scripts/test-deploy validates this file against the Kubernetes
# schemas and checks it against the image and the server's flags.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sdr-gain
  labels:
    app.kubernetes.io/name: sdr-gain
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: sdr-gain
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sdr-gain
        app.kubernetes.io/component: server
      annotations:
        # Prometheus' kubernetes_sd pod role (the usual relabelling on these annotations).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # > the preStop pause (5 s) + SDR_GAIN_DRAIN_TIMEOUT_MS (10 s): admitted work is answered.
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sdr-gain
          image: sdr-gain:latest
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            - name: SDR_GAIN_HTTP_ADDR
              value: 0.0.0.0:8080
            - name: SDR_GAIN_GRPC_ADDR
              value: 0.0.0.0:50051
            - name: SDR_GAIN_METRICS_ADDR
              value: 0.0.0.0:9090
            - name: SDR_GAIN_DRAIN_TIMEOUT_MS
              value: "10000"
            - name: SDR_GAIN_INFERENCE_THREADS
              value: "2"
            - name: SDR_GAIN_INTRA_OP_THREADS
              value: "1"
            - name: SDR_GAIN_LOG_FORMAT
              value: json
            # API tokens (README, "Authentication") from a Secret; the probes and /metrics stay
            # open (keep SDR_GAIN_AUTH_HEALTH off: the kubelet's probes send no token).
            #   kubectl create secret generic sdr-gain-auth --from-literal=tokens=$(openssl rand -hex 24)
            # - name: SDR_GAIN_AUTH_TOKENS
            #   valueFrom:
            #     secretKeyRef: {name: sdr-gain-auth, key: tokens}
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # Ready once the model is loaded and warmed up; not ready while draining (SIGTERM).
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 1
            failureThreshold: 30
          lifecycle:
            preStop:
              # Lets the endpoints drop this pod before SIGTERM makes it refuse new work (503).
              exec:
                command: ["/bin/sleep", "5"]
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
            limits:
              cpu: "2"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
          # another model: mount it over the shipped one, e.g. from a PersistentVolumeClaim
          #   - name: model
          #     mountPath: /opt/sdr-gain/models/sdr-gain-coco
          #     readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
