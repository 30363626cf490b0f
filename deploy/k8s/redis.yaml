# The snapshot store (--snapshot-store redis://xstreamvggt-redis:6379/0): a draining server pod
# saves its resumable sessions here (TTL = the resume window) and the pod a client reconnects to
# resumes them. Sessions are transient (seconds), so no persistence: a Redis restart loses only
# the sessions waiting in it.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: xstreamvggt-redis
  labels:
    app.kubernetes.io/name: xstreamvggt
    app.kubernetes.io/component: snapshot-store
spec:
  replicas: 1
  serviceName: xstreamvggt-redis
  selector:
    matchLabels:
      app.kubernetes.io/name: xstreamvggt
      app.kubernetes.io/component: snapshot-store
  template:
    metadata:
      labels:
        app.kubernetes.io/name: xstreamvggt
        app.kubernetes.io/component: snapshot-store
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
      containers:
        - name: redis
          image: redis:7.2-alpine
          args: ["--save", "", "--appendonly", "no", "--maxmemory", "4gb", "--maxmemory-policy", "volatile-ttl"]
          ports:
            - name: redis
              containerPort: 6379
              protocol: TCP
          resources:
            requests:
              cpu: 250m
              memory: 1Gi
            limits:
              memory: 5Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          readinessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
---
apiVersion: v1
kind: Service
metadata:
  name: xstreamvggt-redis
  labels:
    app.kubernetes.io/name: xstreamvggt
    app.kubernetes.io/component: snapshot-store
spec:
  selector:
    app.kubernetes.io/name: xstreamvggt
    app.kubernetes.io/component: snapshot-store
  ports:
    - name: redis
      port: 6379
      targetPort: redis
      protocol: TCP
