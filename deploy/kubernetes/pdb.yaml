# Keeps one pod serving through voluntary disruptions (node drains, cluster upgrades).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sdr-gain
  labels:
    app.kubernetes.io/name: sdr-gain
    app.kubernetes.io/component: server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: sdr-gain
      app.kubernetes.io/component: server
