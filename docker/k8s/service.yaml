apiVersion: v1
kind: Service
metadata:
  name: mambatalk
spec:
  selector: { app: mambatalk }
  ports:
    - { name: http, port: 80, targetPort: http }
  # Websocket sessions are long-lived: keep a client on one pod.
  sessionAffinity: ClientIP
