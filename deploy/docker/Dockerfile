# syntax=docker/dockerfile:1.7
# XStreamVGGT gRPC server image. Build from the repository root:
#   docker build -f deploy/docker/Dockerfile -t xstreamvggt:latest .
# Model weights are never baked in: mount a folder at /models (and pass --checkpoint /models/...)
# or let the server fetch a Hugging Face repo id into the HF cache volume at /var/cache/huggingface.

# --- build: a pure-Python wheel of this project (no CUDA needed) ---------------------------
FROM python:3.11.11-slim-bookworm AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY xstreamvggt ./xstreamvggt
COPY server ./server
COPY client ./client
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

# --- runtime: CUDA PyTorch base (torch already inside; pip keeps it, as it meets torch>=2.8) -
FROM pytorch/pytorch:2.8.0-cuda12.9-cudnn9-runtime AS runtime

ARG APP_UID=10001
# XSV_COMPILE_CACHE_DIR: `--compile` keeps its compiled kernels on the weights volume, so that a
# restarted container's warm-up loads them instead of compiling again (docs/deploy.md).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HF_HOME=/var/cache/huggingface \
    XSV_COMPILE_CACHE_DIR=/var/cache/huggingface/torch-compile \
    XSV_HOST=0.0.0.0 \
    XSV_PORT=50051 \
    XSV_HEALTH_PORT=50052 \
    XSV_METRICS_PORT=9100

# The wheel is bind-mounted from the build stage, so it never lands in a layer. dumb-init (a
# static binary from PyPI) runs as PID 1: the kernel drops SIGTERM to a PID 1 without a handler,
# and the server installs its drain handler only after the model has loaded (minutes on a cold
# HF cache), so without it `docker stop` / a pod deletion during start-up waits for SIGKILL.
# redis: the client of --snapshot-store redis://... (compose and k8s run a Redis for it).
# g++ (with gcc and the C library headers): `--compile` needs a compiler at run time, which the
# CUDA runtime base lacks: Triton builds its kernel launchers with gcc, inductor's CPU kernels are
# C++. Unpinned: the compiler follows the base image's Ubuntu updates.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++ \
    && rm -rf /var/lib/apt/lists/*
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-cache-dir dumb-init==1.2.5.post1 redis==5.2.1 /wheels/*.whl \
    && groupadd --system --gid "${APP_UID}" xsv \
    && useradd --system --uid "${APP_UID}" --gid "${APP_UID}" --create-home --home-dir /home/xsv xsv \
    && mkdir -p /var/cache/huggingface /models \
    && chown xsv:xsv /var/cache/huggingface

COPY --chmod=0755 deploy/docker/grpc_health_probe.py /usr/local/bin/xsv-health
COPY --chmod=0755 deploy/docker/prestop.py /usr/local/bin/xsv-prestop

# Numeric, so that Kubernetes runAsNonRoot can verify it.
USER ${APP_UID}:${APP_UID}
WORKDIR /home/xsv
VOLUME ["/var/cache/huggingface"]

# 50051: gRPC (sessions, info, grpc.health.v1, reflection); 50052: grpc.health.v1 only, on its
# own threads, for probes (never starved by streams); 9100: Prometheus /metrics
EXPOSE 50051 50052 9100

# Model loading can take a while on first start (weights download into the HF cache volume).
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
    CMD ["python", "/usr/local/bin/xsv-health", "--timeout", "4"]

# SIGTERM (forwarded by dumb-init) starts the server's graceful drain; give `docker stop -t` more
# than the drain grace.
# Every flag also reads XSV_<FLAG>: the ports above come from XSV_PORT / XSV_HEALTH_PORT /
# XSV_METRICS_PORT (one source for the server and the health probe); the arguments pick the model.
STOPSIGNAL SIGTERM
ENTRYPOINT ["dumb-init", "--", "xstreamvggt", "serve"]
# bfloat16 aggregator on the GPU: what docs/deploy.md sizes a GPU by (484 default sessions on 80 GB, 270 in
# float32). Arguments given to `docker run IMAGE ...` replace these: pass --dtype bfloat16 (or XSV_DTYPE) again.
CMD ["--checkpoint", "lch01/StreamVGGT", "--dtype", "bfloat16"]
