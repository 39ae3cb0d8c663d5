# The relocalization service: REST on 8000 (`http`), gRPC on 50051 (`grpc`).
# CPU requests = limits = RELOC_ONNX_THREADS = RELOC_MAX_CONCURRENCY = 1: each pod computes one
# frame at a time on its core. One server process does not fill two cores (its event loop and
# the Python between the kernels share one GIL: 1.64 of 2 under load), two fill them
# (docs/benchmarks.md, bench-load's side by side with two processes), so the service scales
# out by one-core pods. Memory: 320 MiB resident after warm-up, 470 MiB at peak under the
# hostile-input tests (docs/api.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: reloc
  labels: {app.kubernetes.io/name: reloc}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: reloc}
  template:
    metadata:
      labels: {app.kubernetes.io/name: reloc}
    spec:
      # Longer than the drain: readiness turns 503 at SIGTERM, in-flight frames finish, gRPC
      # gets 5 s to end its calls (service/api/serve.py), after the preStop pause.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      initContainers:
        # The pose kernels were compiled into the image at build time; numba wants a
        # writable cache, so the baked one is copied to a volume (a pod on another CPU model
        # recompiles there once, ~1 min, which the startup probe allows).
        - name: numba-cache
          image: reloc:latest
          command: ["sh", "-c", "mkdir -p /cache/numba && cp -r /app/.numba-cache/. /cache/numba/"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: numba-cache, mountPath: /cache}
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {cpu: 500m, memory: 128Mi}
      containers:
        - name: reloc
          image: reloc:latest
          args: ["reloc", "serve", "--api-keys", "/etc/reloc/keys/keys.txt"]
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
            - {name: grpc, containerPort: 50051, protocol: TCP}
          env:
            - {name: RELOC_HOST, value: "0.0.0.0"}
            - {name: RELOC_PORT, value: "8000"}
            - {name: RELOC_GRPC_PORT, value: "50051"}
            - {name: RELOC_SCENES_DIR, value: /app/scene_maps}
            - {name: RELOC_ONNX_THREADS, value: "1"}
            - {name: RELOC_MAX_CONCURRENCY, value: "1"}
            - {name: RELOC_MAX_QUEUE, value: "4"}
            - {name: NUMBA_CACHE_DIR, value: /cache/numba}
            - {name: TMPDIR, value: /tmp}
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {cpu: "1", memory: 1Gi}
          startupProbe:  # first start: model warm-up, or a kernel compile on a new CPU model
            httpGet: {path: /health/ready, port: http}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 36
          readinessProbe:
            httpGet: {path: /health/ready, port: http}
            periodSeconds: 5
            timeoutSeconds: 1
            failureThreshold: 2
          livenessProbe:  # answers within 100 ms even when saturated (tests/api/test_load.py)
            httpGet: {path: /health/live, port: http}
            periodSeconds: 10
            timeoutSeconds: 1
            failureThreshold: 3
          lifecycle:
            preStop:  # let the Service stop sending before the drain starts
              exec: {command: ["sleep", "5"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: api-keys, mountPath: /etc/reloc/keys, readOnly: true}
            - {name: numba-cache, mountPath: /cache}
            - {name: tmp, mountPath: /tmp}  # multipart uploads over 1 MiB spool here
      volumes:
        - name: api-keys
          secret:
            secretName: reloc-api-keys  # keys.txt: NAME:SHA256HEX[:scenes] lines
            items: [{key: keys.txt, path: keys.txt}]
        - name: numba-cache
          emptyDir: {sizeLimit: 256Mi}
        - name: tmp
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
