# Session store (orchestrator.session_store: redis). Sessions are short-lived state: no persistence.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: robocritic-redis
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: robocritic-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: robocritic-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
      containers:
        - name: redis
          image: redis:7.4-alpine
          args: ["--save", "", "--appendonly", "no"]
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
          resources:
            requests: {cpu: 100m, memory: 128Mi}
            limits: {memory: 512Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: robocritic-redis
spec:
  selector:
    app.kubernetes.io/name: robocritic-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
