# The pods' own identity; the service calls no Kubernetes API, so no token is mounted (deployment.yaml).
apiVersion: v1
kind: ServiceAccount
metadata:
  name: grasp-detect
automountServiceAccountToken: false
