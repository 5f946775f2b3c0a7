# KEDA (keda.sh) scales the plans Deployment on requests waiting in its model queues, not running:
# plans_queued_requests summed over the pods, from the Prometheus that scrapes them (deploy/k8s's
# annotations). It replaces hpa.yaml: KEDA makes its own HorizontalPodAutoscaler, so apply one or the
# other (kubectl delete -f deploy/k8s/hpa.yaml; kubectl apply -f deploy/keda/scaledobject.yaml).
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: plans
  labels:
    app.kubernetes.io/name: plans
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: plans
  minReplicaCount: 2
  maxReplicaCount: 8
  pollingInterval: 15
  cooldownPeriod: 300
  triggers:
    - type: prometheus
      metadata:
        serverAddress: http://prometheus.monitoring.svc:9090
        # one more pod per 8 requests waiting: a queue that grows means the pods run at capacity (add your
        # scrape job's label to the selector when this Prometheus scrapes other plans deployments too)
        query: sum(plans_queued_requests)
        threshold: "8"
