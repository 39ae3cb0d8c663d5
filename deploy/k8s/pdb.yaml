apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: reloc
  labels: {app.kubernetes.io/name: reloc}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: reloc}
