apiVersion: v1
kind: Service
metadata:
  name: plans
  labels:
    app.kubernetes.io/name: plans
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: plans
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
    # the Open Inference Protocol over gRPC; gRPC keeps one HTTP/2 connection open, so a ClusterIP spreads
    # clients, not calls: for per-call balancing put a gRPC-aware proxy (or a headless Service) in front
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
