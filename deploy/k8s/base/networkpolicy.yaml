# Only the two service ports are reachable; the service opens no connections of its own.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: grasp-detect
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/component: server
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - ports:
        - port: 8000
          protocol: TCP
        - port: 50051
          protocol: TCP
  egress: []
