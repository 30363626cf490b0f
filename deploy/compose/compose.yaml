# XStreamVGGT stack: the gRPC server on one GPU, Prometheus scraping it, Grafana with the dashboard.
#   docker compose -p xstreamvggt -f deploy/compose/compose.yaml up -d --build
# gRPC on localhost:50051, metrics on :9100, Prometheus on :9090, Grafana on :3000
# (dashboard "XStreamVGGT serving"; anonymous viewer access, admin password GRAFANA_ADMIN_PASSWORD).

services:
  server:
    build:
      context: ../..
      dockerfile: deploy/docker/Dockerfile
    image: xstreamvggt:latest
    # A Hugging Face repo id (downloaded once into the hf-cache volume) or a path under /models.
    command:
      - --checkpoint
      - ${XSV_CHECKPOINT:-lch01/StreamVGGT}
      # bfloat16 aggregator (heads float32): half the weights, smaller caches; the sizing in docs/deploy.md
      - --dtype
      - bfloat16
      - --host
      - 0.0.0.0
      - --port
      - "50051"
      - --metrics-port
      - "9100"
      - --health-port
      - "50052"
      # a drain (SIGTERM, `docker compose up` of a new image) saves resumable sessions in Redis;
      # the restarted server resumes them for clients that reconnect within the window
      - --snapshot-store
      - redis://redis:6379/0
      - --resume-window
      - "60"
      # - --compile   # torch.compile + CUDA graphs, warmed up before serving; the compiled kernels
      #                 are kept in the hf-cache volume (XSV_COMPILE_CACHE_DIR): docs/deploy.md
    environment:
      - HF_TOKEN   # passed through from the host only when set (gated or private repos)
    ports:
      - "${GRPC_PORT:-50051}:50051"
      - "${METRICS_PORT:-9100}:9100"
    volumes:
      - hf-cache:/var/cache/huggingface
      - ${XSV_MODELS_DIR:-./models}:/models:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      # the probe-only health port (not published: only the container's own probe uses it)
      test: ["CMD", "python", "/usr/local/bin/xsv-health", "--addr", "127.0.0.1:50052", "--timeout", "4"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 180s
    # SIGTERM drains (finish in-flight frames, snapshot resumable sessions into Redis, tell
    # clients); must exceed the server's drain grace (30 s; one 1B session snapshots in seconds).
    stop_grace_period: 60s
    depends_on:
      - redis
    restart: unless-stopped

  redis:
    # the snapshot store: sessions of a draining server wait here (TTL = the resume window)
    image: redis:7.2-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no", "--maxmemory", "4gb",
              "--maxmemory-policy", "volatile-ttl"]
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      # No --web.enable-lifecycle: it would let anyone who reaches the published port shut
      # Prometheus down (POST /-/quit). Reload edited rules with `docker compose kill -s HUP prometheus`.
    ports:
      - "${PROMETHEUS_PORT:-9090}:9090"
    volumes:
      - ../prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ../prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    depends_on:
      - server
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.4
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/xstreamvggt.json
    ports:
      - "${GRAFANA_PORT:-3000}:3000"
    volumes:
      - ../grafana/provisioning:/etc/grafana/provisioning:ro
      - ../grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  hf-cache:
  prometheus-data:
  grafana-data:
