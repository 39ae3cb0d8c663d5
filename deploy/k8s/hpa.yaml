apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: reloc
  labels: {app.kubernetes.io/name: reloc}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: reloc}
  minReplicas: 4
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
