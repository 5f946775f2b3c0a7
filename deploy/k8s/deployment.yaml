# One GPU per pod. The API token comes from the Secret `plans-api-token` (key `token`), which
# deploy/README.md creates; the pod does not start without it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: plans
  labels:
    app.kubernetes.io/name: plans
spec:
  replicas: 2
  revisionHistoryLimit: 3
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: plans
  template:
    metadata:
      labels:
        app.kubernetes.io/name: plans
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: plans
          image: registry.example.com/plans:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 8001
              protocol: TCP
          envFrom:
            - configMapRef:
                name: plans-config
          env:
            - name: PLANS_API_TOKEN
              valueFrom:
                secretKeyRef:
                  name: plans-api-token
                  key: token
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              memory: 8Gi
              nvidia.com/gpu: 1
          # loading and warming the engines (TensorRT builds its own) may take minutes; the gRPC port opens only
          # then, and grpc.health.v1 answers SERVING: the pod starts once both protocols serve
          startupProbe:
            grpc:
              port: 8001
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          lifecycle:
            # let the Service stop routing here before uvicorn stops accepting (SIGTERM)
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
