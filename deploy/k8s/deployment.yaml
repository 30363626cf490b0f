# XStreamVGGT server: one GPU per pod; sessions are long gRPC streams pinned to one pod.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: xstreamvggt
  labels:
    app.kubernetes.io/name: xstreamvggt
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: xstreamvggt
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never take away capacity first: a new pod must be ready before an old one drains.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: xstreamvggt
        app.kubernetes.io/component: server
      annotations:
        # Scraped by Prometheus' kubernetes_sd pod role (deploy/prometheus/prometheus-kubernetes.yml).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      # > preStop delay (5 s) + server drain grace (--drain-grace 30 s) + the server's shutdown
      # after the grace (gRPC stop wait up to 5.5 s, handler-thread joins up to 5 s) + margin.
      terminationGracePeriodSeconds: 60
      # The server never calls the Kubernetes API: no token in the pod for an attacker to use,
      # and no *_SERVICE_HOST/_PORT variables from every Service in the namespace.
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        # Re-own the (multi-GB) HF cache volume only when its root is not ours yet, not on
        # every pod start (a recursive chown of every weight file).
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: xstreamvggt:0.1.0
          imagePullPolicy: IfNotPresent
          args:
            - --checkpoint
            - lch01/StreamVGGT
            # bfloat16 aggregator (heads float32): half the weights, smaller caches; the sizing in docs/deploy.md
            - --dtype
            - bfloat16
            - --host
            - 0.0.0.0
            - --port
            - "50051"
            - --metrics-port
            - "9100"
            # grpc.health.v1 alone on its own port and threads: probes never wait behind streams
            - --health-port
            - "50052"
            - --drain-grace
            - "30"
            # a drain saves resumable sessions in Redis (deploy/k8s/redis.yaml); the pod the client
            # reconnects to resumes them (one 1B session snapshots in seconds, within the grace)
            - --snapshot-store
            - redis://xstreamvggt-redis:6379/0
            - --resume-window
            - "60"
          env:
            - name: HF_HOME
              value: /var/cache/huggingface
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9100
              protocol: TCP
            - name: health
              containerPort: 50052
              protocol: TCP
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          # Native gRPC probes (grpc.health.v1) on the probe-only --health-port: it has its own
          # threads, so silent or flooding streams on 50051 cannot make a probe time out (and the
          # pod restart, dropping every session). Loading the 1.2B model can take minutes on a
          # cold cache, so liveness and readiness wait for the startup probe. With --compile the
          # warm-up comes on top (`compile_warmup` seconds in the log; a restart loads the compiled
          # kernels from XSV_COMPILE_CACHE_DIR on the PVC): raise failureThreshold if it gets close.
          startupProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            failureThreshold: 60
            timeoutSeconds: 5
          # Two misses (~10 s) before a pod leaves the Service: one slow Check under load must
          # not flap it out of every client's DNS. A drain needs no fast readiness: a
          # terminating pod's endpoints are withdrawn at once, and it refuses new sessions.
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            failureThreshold: 2
            timeoutSeconds: 3
          # NOT_SERVING during drain must not get the pod killed before the grace ends:
          # 6 x 10 s > drain grace.
          livenessProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            failureThreshold: 6
            timeoutSeconds: 5
          lifecycle:
            preStop:
              exec:
                command: ["python", "/usr/local/bin/xsv-prestop", "--delay", "5", "--timeout", "50"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: hf-cache
              mountPath: /var/cache/huggingface
            - name: tmp
              mountPath: /tmp
            - name: home-cache
              mountPath: /home/xsv/.cache
      volumes:
        # Weights live in a shared Hugging Face cache (downloaded once), never in the image.
        - name: hf-cache
          persistentVolumeClaim:
            claimName: xstreamvggt-hf-cache
        - name: tmp
          emptyDir: {}
        - name: home-cache
          emptyDir: {}
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
