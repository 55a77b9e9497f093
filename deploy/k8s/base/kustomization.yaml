apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: grasp
labels:
  - pairs:
      app.kubernetes.io/name: grasp-detect
      app.kubernetes.io/part-of: grasp-detect
    includeSelectors: true
resources:
  - namespace.yaml
  - serviceaccount.yaml
  - deployment.yaml
  - service-http.yaml
  - service-grpc.yaml
  - hpa.yaml
  - pdb.yaml
  - networkpolicy.yaml
# The runtime image of ../../Dockerfile (docker build -t grasp-detect:0.1.0 .); point it at your registry,
# by digest: kustomize edit set image grasp-detect=REGISTRY/grasp-detect@sha256:...
images:
  - name: grasp-detect
    newTag: 0.1.0
