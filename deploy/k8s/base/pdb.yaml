# Voluntary disruptions (node drains, upgrades) take at most one pod at a time; with one replica the
# drain still proceeds (minAvailable would block it).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: grasp-detect
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: server
