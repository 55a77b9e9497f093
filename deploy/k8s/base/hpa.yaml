# Scales the Deployment on CPU: inference and decoding are CPU-bound, and the batcher's queue turns
# excess load into latency before 503s, so CPU is the earliest signal.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: grasp-detect
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: grasp-detect
  minReplicas: 1
  maxReplicas: 4
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70  # of the 1-CPU request
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300  # a new pod costs a model warm-up: do not flap
