# kubectl apply -k deploy/kubernetes/   (the KServe resources are in kserve/, applied on their own)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
images:
  - name: sdr-gain
    newTag: latest
