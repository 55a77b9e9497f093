# HTTP: a ClusterIP Service; kube-proxy spreads connections over the ready pods (keep-alive connections
# stay on one pod, so many clients spread well; for per-request spreading put an Ingress in front).
apiVersion: v1
kind: Service
metadata:
  name: grasp-http
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8000
      targetPort: http
