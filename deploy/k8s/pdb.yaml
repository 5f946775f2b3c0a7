# Node drains keep at least one pod serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: plans
  labels:
    app.kubernetes.io/name: plans
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: plans
