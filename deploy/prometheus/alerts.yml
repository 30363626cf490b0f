# Alert rules for XStreamVGGT servers. Unit tests: deploy/prometheus/alerts_test.yml
#   promtool test rules deploy/prometheus/alerts_test.yml
# Thresholds are the service's defaults; change them here (and in the tests) for your SLO.
groups:
  - name: xstreamvggt
    rules:
      # Memory: the admission controller never exceeds capacity, so near-full means new
      # sessions start being refused (RESOURCE_EXHAUSTED). Add replicas before that.
      - alert: XStreamVGGTMemoryCapacityHigh
        expr: |
          max by (instance) (
            xstreamvggt_cache_reserved_bytes / (xstreamvggt_capacity_bytes > 0)
          ) > 0.9
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: session memory {{ $value | humanizePercentage }} reserved"
          description: >-
            More than 90% of the device's session capacity (cache budgets plus activation
            workspace) is reserved. New sessions that do not fit are refused with
            RESOURCE_EXHAUSTED. Scale out (more replicas) or lower the per-session budget.

      # Device memory beyond the plan the admission controller packs by (weights + batch workspace +
      # CUDA-graph slots and pools + session capacity, fixed at start). Never on a CPU server (there
      # the allocator's bytes are the weights and caches in use).
      - alert: XStreamVGGTDeviceMemoryOverPlan
        expr: |
          max by (instance) (
            xstreamvggt_device_memory_reserved_bytes - (xstreamvggt_device_bytes > 0)
          ) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: device memory {{ $value | humanize1024 }}B over the server's plan"
          description: >-
            The GPU memory allocator holds more than the server planned for at start
            (xstreamvggt_device_bytes). It is using the reserve (--memory-reserve-bytes), and
            out-of-memory errors can follow. Likely causes: CUDA graphs recorded after the
            compile warm-up, or allocator fragmentation. Drain and restart the replica, and report
            it with its server_start log line.

      # Session slots (--max-sessions or the compute limit from the target FPS).
      - alert: XStreamVGGTSessionCapacityHigh
        expr: |
          max by (instance) (
            xstreamvggt_sessions_active / (xstreamvggt_sessions_capacity > 0)
          ) > 0.9
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | humanizePercentage }} of session slots in use"
          description: >-
            More than 90% of the session slots are taken (the compute limit or --max-sessions).
            New sessions will be refused soon. Scale out.

      # End-to-end latency SLO: p95 from frame received to result sent, 500 ms.
      - alert: XStreamVGGTLatencyP95High
        expr: |
          histogram_quantile(0.95,
            sum by (instance, le) (rate(xstreamvggt_end_to_end_latency_seconds_bucket[5m]))
          ) > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: p95 frame latency {{ $value | humanizeDuration }} (SLO 500ms)"
          description: >-
            The 95th percentile end-to-end latency per frame is above the 500 ms SLO. The GPU is
            out of compute for the current sessions (check FPS and batch size), or frames queue up.
            Lower the compute limit (target FPS per session) or add replicas.

      # Refusals for lack of room (not bad input, not drain, not one client's caps
      # session_bytes / client_quota): clients are being turned away.
      - alert: XStreamVGGTAdmissionRejectionsRising
        expr: |
          sum by (instance) (
            rate(xstreamvggt_admission_rejections_total{reason=~"sessions|compute|memory|queue_full|queue_timeout|grpc_concurrency"}[5m])
          ) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | printf \"%.2f\" }} sessions/s refused for capacity"
          description: >-
            Sessions are refused for the session limit, memory, compute, stream slots or a
            full/timed-out admission queue for 10 minutes (more than 3 per minute). Clients retry on other replicas; if every replica
            refuses, the fleet is too small.

      # A stalled worker: sessions are open but nothing comes out. Idle sessions are freed by
      # the idle timeout, so open sessions without any processed frame for 5 minutes mean trouble.
      - alert: XStreamVGGTNoFramesProcessed
        expr: |
          max by (instance) (xstreamvggt_sessions_active) > 0
          and on (instance)
          sum by (instance) (rate(xstreamvggt_frames_processed_total[2m])) == 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }}: sessions active but no frames processed"
          description: >-
            The server holds open sessions but has processed no frame for 5 minutes. The batching
            worker is stuck or the device is wedged. Check logs and device health; restart the pod
            (its sessions end and clients reconnect elsewhere).

      # The snapshot store (--snapshot-store) failed a save or a restore: the server serves on, but a
      # drain (a rollout) now ends the sessions it cannot save, and resumes from the store are refused.
      - alert: XStreamVGGTSnapshotStoreErrors
        expr: |
          sum by (instance) (increase(xstreamvggt_snapshot_store_errors_total[10m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: the snapshot store failed a save or a restore"
          description: >-
            The server could not write a drained session to its snapshot store, or could not look
            one up for a resume, in the last 10 minutes (xstreamvggt_snapshot_store_errors_total;
            the snapshot_store_error log events say why). Clients of those sessions start over
            instead of resuming. Check that the store (Redis, or the shared folder) is up and
            reachable from every replica before the next rollout.

      - alert: XStreamVGGTDown
        expr: up{job=~".*xstreamvggt.*"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }}: metrics endpoint down"
          description: >-
            Prometheus cannot scrape the server's /metrics for 2 minutes: the process is down,
            restarting, or its metrics port is unreachable.

      # Nothing serves at all: every replica is down, or none is scheduled (pods Pending for lack
      # of a free GPU, a Deployment scaled to 0). XStreamVGGTDown needs a target that reports
      # up == 0; with service discovery a fleet without pods has no target and would stay silent.
      - alert: XStreamVGGTNoReplicaUp
        expr: absent(up{job=~".*xstreamvggt.*"} == 1)
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "no XStreamVGGT replica is up"
          description: >-
            Prometheus has scraped no XStreamVGGT replica successfully for 2 minutes: all of
            them are down, or none is running (check the pods' scheduling: GPUs, quotas, images).
            Every new session is refused.
