# Scales on CPU, which metrics-server reports everywhere: request decoding, batching and
# encoding run on the pod's CPU in proportion to the request rate. deploy/README.md shows
# how to scale on the service's own in-flight metric instead, through a Prometheus adapter.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: plans
  labels:
    app.kubernetes.io/name: plans
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: plans
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
