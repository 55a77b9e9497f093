# gRPC keeps one HTTP/2 connection open per channel, so a ClusterIP Service would pin each client to one
# pod. Headless instead: DNS returns every ready pod's address and the client balances per request
# (grasp_client asks gRPC for round_robin: grpc://grasp-grpc.grasp.svc.cluster.local:50051).
apiVersion: v1
kind: Service
metadata:
  name: grasp-grpc
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
