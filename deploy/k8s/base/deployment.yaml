apiVersion: apps/v1
kind: Deployment
metadata:
  name: grasp-detect
  annotations:
    checkov.io/skip1: "CKV_K8S_43=The image is built by this project and has a digest only once pushed to your registry, so the overlay that names the registry pins it by digest (kustomize edit set image, see docs/deployment.md)."
spec:
  # No replicas: the HorizontalPodAutoscaler (hpa.yaml) owns the count; a fixed one here would reset it on every apply.
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0  # a new pod is ready (model warmed) before an old one goes
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/component: server
      annotations:
        # Prometheus' kubernetes_sd pod role keeps pods with these (the usual relabelling convention).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: grasp-detect
      automountServiceAccountToken: false
      # preStop sleep (5 s) + GRASP_SHUTDOWN_GRACE_S (10 s) to drain admitted requests + margin, before SIGKILL.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's grasp user (Dockerfile)
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/component: server
      containers:
        - name: grasp-serve
          image: grasp-detect
          imagePullPolicy: Always
          ports:
            - name: http
              containerPort: 8000
            - name: grpc
              containerPort: 50051
          env:
            - name: GRASP_HOST
              value: 0.0.0.0
            - name: GRASP_HTTP_PORT
              value: "8000"
            - name: GRASP_GRPC_PORT
              value: "50051"
            # onnxruntime would size its pool to the node's cores, not the pod's CPU limit.
            - name: GRASP_INTRA_OP_THREADS
              value: "2"
            - name: GRASP_PREPROCESS_WORKERS
              value: "2"
            - name: GRASP_SHUTDOWN_GRACE_S
              value: "10"
          # The image runs grasp-serve on jemalloc (Dockerfile, LD_PRELOAD). Measured (docs/reliability.md, the 1500 s
          # soak on jemalloc of 2026-12-22): RSS 363 MiB at start on the bundled model, 425 MiB peak under load, 370 MiB
          # after it; the request is that peak plus a quarter, the limit more than twice it.
          resources:
            requests:
              cpu: "1"
              memory: 544Mi
            limits:
              cpu: "2"
              memory: 1Gi
          # Warm-up (model load + a warm batch per size) may take a while on a cold node: the startup
          # probe allows 120 s, and only then do liveness and readiness start.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 60
            timeoutSeconds: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 3
            timeoutSeconds: 2
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
            timeoutSeconds: 2
          lifecycle:
            preStop:
              # Endpoints are removed asynchronously after the pod starts terminating: keep serving a few
              # seconds so the Services and gRPC clients stop sending here before SIGTERM closes the ports.
              exec:
                command: ["sleep", "5"]
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            # The only writable path: multipart uploads that spill over Starlette's in-memory limit.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
