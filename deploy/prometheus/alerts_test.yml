# promtool unit tests for alerts.yml:  promtool test rules deploy/prometheus/alerts_test.yml
rule_files:
  - alerts.yml
evaluation_interval: 1m

tests:
  # Memory: a at 95% of capacity fires after `for: 5m`; b at 50% never does.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_cache_reserved_bytes{instance="a:9100", job="xstreamvggt"}'
        values: '95x15'
      - series: 'xstreamvggt_capacity_bytes{instance="a:9100", job="xstreamvggt"}'
        values: '100x15'
      - series: 'xstreamvggt_cache_reserved_bytes{instance="b:9100", job="xstreamvggt"}'
        values: '50x15'
      - series: 'xstreamvggt_capacity_bytes{instance="b:9100", job="xstreamvggt"}'
        values: '100x15'
    alert_rule_test:
      - eval_time: 3m
        alertname: XStreamVGGTMemoryCapacityHigh
        exp_alerts: []
      - eval_time: 10m
        alertname: XStreamVGGTMemoryCapacityHigh
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: session memory 95% reserved"
              description: >-
                More than 90% of the device's session capacity (cache budgets plus activation
                workspace) is reserved. New sessions that do not fit are refused with
                RESOURCE_EXHAUSTED. Scale out (more replicas) or lower the per-session budget.

  # Device memory over plan: a's allocator holds 1.5 GiB more than planned for 15 minutes and fires after
  # `for: 10m`; b stays within its plan; c has no plan yet (0) and must not fire.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_device_memory_reserved_bytes{instance="a:9100"}'
        values: '81604378624x20'
      - series: 'xstreamvggt_device_bytes{instance="a:9100"}'
        values: '79993765888x20'
      - series: 'xstreamvggt_device_memory_reserved_bytes{instance="b:9100"}'
        values: '70000000000x20'
      - series: 'xstreamvggt_device_bytes{instance="b:9100"}'
        values: '79993765888x20'
      - series: 'xstreamvggt_device_memory_reserved_bytes{instance="c:9100"}'
        values: '1000x20'
      - series: 'xstreamvggt_device_bytes{instance="c:9100"}'
        values: '0x20'
    alert_rule_test:
      - eval_time: 5m
        alertname: XStreamVGGTDeviceMemoryOverPlan
        exp_alerts: []
      - eval_time: 15m
        alertname: XStreamVGGTDeviceMemoryOverPlan
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: device memory 1.5GiB over the server's plan"
              description: >-
                The GPU memory allocator holds more than the server planned for at start
                (xstreamvggt_device_bytes). It is using the reserve (--memory-reserve-bytes), and
                out-of-memory errors can follow. Likely causes: CUDA graphs recorded after the
                compile warm-up, or allocator fragmentation. Drain and restart the replica, and report
                it with its server_start log line.

  # Session slots: 10 of 10 fires; zero capacity (not yet measured) must not divide into +Inf.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_sessions_active{instance="a:9100"}'
        values: '10x15'
      - series: 'xstreamvggt_sessions_capacity{instance="a:9100"}'
        values: '10x15'
      - series: 'xstreamvggt_sessions_active{instance="c:9100"}'
        values: '3x15'
      - series: 'xstreamvggt_sessions_capacity{instance="c:9100"}'
        values: '0x15'
    alert_rule_test:
      - eval_time: 10m
        alertname: XStreamVGGTSessionCapacityHigh
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: 100% of session slots in use"
              description: >-
                More than 90% of the session slots are taken (the compute limit or --max-sessions).
                New sessions will be refused soon. Scale out.

  # Latency: a's frames all take 0.5-1 s (p95 ~0.975 s) and fire; b's take < 0.1 s.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="a:9100", le="0.1"}'
        values: '0x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="a:9100", le="0.5"}'
        values: '0x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="a:9100", le="1"}'
        values: '0+600x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="a:9100", le="+Inf"}'
        values: '0+600x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="b:9100", le="0.1"}'
        values: '0+600x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="b:9100", le="0.5"}'
        values: '0+600x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="b:9100", le="1"}'
        values: '0+600x30'
      - series: 'xstreamvggt_end_to_end_latency_seconds_bucket{instance="b:9100", le="+Inf"}'
        values: '0+600x30'
    alert_rule_test:
      - eval_time: 8m
        alertname: XStreamVGGTLatencyP95High
        exp_alerts: []
      - eval_time: 20m
        alertname: XStreamVGGTLatencyP95High
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: p95 frame latency 975ms (SLO 500ms)"
              description: >-
                The 95th percentile end-to-end latency per frame is above the 500 ms SLO. The GPU is
                out of compute for the current sessions (check FPS and batch size), or frames queue up.
                Lower the compute limit (target FPS per session) or add replicas.

  # Rejections: a refuses 6 sessions/min for memory and fires; b's many `invalid` (client bugs)
  # and c's `draining` (a rollout) refusals are not capacity problems.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_admission_rejections_total{instance="a:9100", reason="memory"}'
        values: '0+6x30'
      - series: 'xstreamvggt_admission_rejections_total{instance="a:9100", reason="compute"}'
        values: '0x30'
      - series: 'xstreamvggt_admission_rejections_total{instance="b:9100", reason="invalid"}'
        values: '0+60x30'
      - series: 'xstreamvggt_admission_rejections_total{instance="c:9100", reason="draining"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: XStreamVGGTAdmissionRejectionsRising
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: 0.10 sessions/s refused for capacity"
              description: >-
                Sessions are refused for the session limit, memory, compute, stream slots or a
                full/timed-out admission queue for 10 minutes (more than 3 per minute). Clients retry on other replicas; if every replica
                refuses, the fleet is too small.

  # Snapshot store: a fails one save at minute 5 and fires until the failure leaves the 10-minute window;
  # b's counter stays at 0.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_snapshot_store_errors_total{instance="a:9100", operation="save"}'
        values: '0x5 1x25'
      - series: 'xstreamvggt_snapshot_store_errors_total{instance="a:9100", operation="restore"}'
        values: '0x30'
      - series: 'xstreamvggt_snapshot_store_errors_total{instance="b:9100", operation="save"}'
        values: '0x30'
    alert_rule_test:
      - eval_time: 4m
        alertname: XStreamVGGTSnapshotStoreErrors
        exp_alerts: []
      - eval_time: 8m
        alertname: XStreamVGGTSnapshotStoreErrors
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: the snapshot store failed a save or a restore"
              description: >-
                The server could not write a drained session to its snapshot store, or could not look
                one up for a resume, in the last 10 minutes (xstreamvggt_snapshot_store_errors_total;
                the snapshot_store_error log events say why). Clients of those sessions start over
                instead of resuming. Check that the store (Redis, or the shared folder) is up and
                reachable from every replica before the next rollout.
      - eval_time: 20m
        alertname: XStreamVGGTSnapshotStoreErrors
        exp_alerts: []

  # Stall: a has 2 sessions and a flat frame counter; b processes frames; c has no sessions.
  - interval: 1m
    input_series:
      - series: 'xstreamvggt_sessions_active{instance="a:9100"}'
        values: '2x15'
      - series: 'xstreamvggt_frames_processed_total{instance="a:9100"}'
        values: '500x15'
      - series: 'xstreamvggt_sessions_active{instance="b:9100"}'
        values: '2x15'
      - series: 'xstreamvggt_frames_processed_total{instance="b:9100"}'
        values: '0+300x15'
      - series: 'xstreamvggt_sessions_active{instance="c:9100"}'
        values: '0x15'
      - series: 'xstreamvggt_frames_processed_total{instance="c:9100"}'
        values: '900x15'
    alert_rule_test:
      - eval_time: 4m
        alertname: XStreamVGGTNoFramesProcessed
        exp_alerts: []
      - eval_time: 12m
        alertname: XStreamVGGTNoFramesProcessed
        exp_alerts:
          - exp_labels: {severity: critical, instance: "a:9100"}
            exp_annotations:
              summary: "a:9100: sessions active but no frames processed"
              description: >-
                The server holds open sessions but has processed no frame for 5 minutes. The batching
                worker is stuck or the device is wedged. Check logs and device health; restart the pod
                (its sessions end and clients reconnect elsewhere).

  - interval: 1m
    input_series:
      - series: 'up{instance="a:9100", job="xstreamvggt"}'
        values: '1 1 0 0 0 0 0 0'
      - series: 'up{instance="b:9100", job="xstreamvggt"}'
        values: '1x8'
    alert_rule_test:
      - eval_time: 6m
        alertname: XStreamVGGTDown
        exp_alerts:
          - exp_labels: {severity: critical, instance: "a:9100", job: xstreamvggt}
            exp_annotations:
              summary: "a:9100: metrics endpoint down"
              description: >-
                Prometheus cannot scrape the server's /metrics for 2 minutes: the process is down,
                restarting, or its metrics port is unreachable.

  # No replica: nothing to scrape at all (only Prometheus itself) fires; once one replica is
  # up it clears, even while another is down (that one is XStreamVGGTDown's). `_xN` = N gaps:
  # a reports 0 from 5m, b reports 1 from 8m.
  - interval: 1m
    input_series:
      - series: 'up{instance="localhost:9090", job="prometheus"}'
        values: '1x12'
      - series: 'up{instance="a:9100", job="xstreamvggt"}'
        values: '_x5 0 0 0 0 0 0'
      - series: 'up{instance="b:9100", job="xstreamvggt"}'
        values: '_x8 1 1 1'
    alert_rule_test:
      - eval_time: 1m
        alertname: XStreamVGGTNoReplicaUp
        exp_alerts: []
      - eval_time: 4m
        alertname: XStreamVGGTNoReplicaUp
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "no XStreamVGGT replica is up"
              description: >-
                Prometheus has scraped no XStreamVGGT replica successfully for 2 minutes: all of
                them are down, or none is running (check the pods' scheduling: GPUs, quotas, images).
                Every new session is refused.
      - eval_time: 7m
        alertname: XStreamVGGTNoReplicaUp
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "no XStreamVGGT replica is up"
              description: >-
                Prometheus has scraped no XStreamVGGT replica successfully for 2 minutes: all of
                them are down, or none is running (check the pods' scheduling: GPUs, quotas, images).
                Every new session is refused.
      - eval_time: 10m
        alertname: XStreamVGGTNoReplicaUp
        exp_alerts: []
