# In-cluster address of the Deployment: sdr-gain:8080 (HTTP API, health), sdr-gain:50051 (gRPC,
# HTTP/2 cleartext), sdr-gain:9090 (/metrics alone, for a ServiceMonitor).
# gRPC keeps one HTTP/2 connection per client, so a ClusterIP balances connections, not calls:
# a client with many calls should open several channels or use a headless Service
# (clusterIP: None) with client-side balancing.
apiVersion: v1
kind: Service
metadata:
  name: sdr-gain
  labels:
    app.kubernetes.io/name: sdr-gain
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: sdr-gain
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
