# Both transports. gRPC is HTTP/2: one client connection pins to one pod, so balance it per
# call (a gRPC-aware proxy or mesh, or client-side round robin over a headless Service) —
# see docs/deployment.md.
apiVersion: v1
kind: Service
metadata:
  name: reloc
  labels: {app.kubernetes.io/name: reloc}
spec:
  selector: {app.kubernetes.io/name: reloc}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
