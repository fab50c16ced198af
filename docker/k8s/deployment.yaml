apiVersion: apps/v1
kind: Deployment
metadata:
  name: mambatalk
  labels: { app: mambatalk }
spec:
  replicas: 2
  selector:
    matchLabels: { app: mambatalk }
  template:
    metadata:
      labels: { app: mambatalk }
    spec:
      # Sessions drain on SIGTERM: give them time to flush their frames.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: server
          image: mambatalk-server:latest
          args: ["--workers", "2"]
          ports:
            - { name: http, containerPort: 8080 }
          env:
            - { name: MAMBATALK_MAX_SESSIONS, value: "64" }
          resources:
            requests: { cpu: "2", memory: "1Gi" }
            limits: { cpu: "2", memory: "2Gi" }
          readinessProbe:
            httpGet: { path: /ready, port: http }
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: { path: /health, port: http }
            initialDelaySeconds: 10
            periodSeconds: 10
