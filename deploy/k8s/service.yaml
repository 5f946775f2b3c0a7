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
