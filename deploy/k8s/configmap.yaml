# Service settings as PLANS_* environment variables (service/settings.py names every one).
apiVersion: v1
kind: ConfigMap
metadata:
  name: plans-config
  labels:
    app.kubernetes.io/name: plans
data:
  PLANS_MODELS: "wote,resworld"
  PLANS_PROVIDERS: "CUDAExecutionProvider,CPUExecutionProvider"
  PLANS_THREADS: "0"
  PLANS_MAX_BATCH_SIZE: "32"
  PLANS_MAX_QUEUE_DELAY_MS: "2.0"
  PLANS_QUEUE_LIMIT: "256"
  PLANS_REQUEST_TIMEOUT_S: "10.0"
