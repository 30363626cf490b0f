"""Prometheus configuration, alert rules (promtool unit tests) and the Grafana dashboard: every
PromQL expression parses, and every metric it names is one a real server exports on /metrics."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.deploy  # deployment artifacts and tools (each test skips without its tool)

REPO = Path(__file__).resolve().parents[1]
PROM = REPO / "deploy" / "prometheus"
DASHBOARD = REPO / "deploy" / "grafana" / "dashboards" / "xstreamvggt.json"
GRAFANA_VARS = {"$instance": ".*", "$__rate_interval": "1m", "$__interval": "15s", "$__range": "1h"}
_METRIC = re.compile(r"\b(xstreamvggt_[a-z0-9_]+)\b")


def _promtool() -> str:
    exe = shutil.which("promtool")
    if exe is None:
        pytest.skip("promtool not installed (Debian package prometheus, installed by .ci/run)")
    return exe


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([_promtool(), *args], capture_output=True, text=True, timeout=60, cwd=cwd)


def dashboard_exprs() -> list[tuple[str, str]]:
    """(panel title, PromQL with Grafana variables substituted) for every query."""
    dash = json.loads(DASHBOARD.read_text())
    out = []
    for panel in dash["panels"]:
        for t in panel.get("targets", []):
            expr = t["expr"]
            for var, value in GRAFANA_VARS.items():
                expr = expr.replace(var, value)
            assert "$" not in expr, f"unknown Grafana variable in {panel['title']!r}: {expr}"
            out.append((panel["title"], expr))
    return out


def alert_rules() -> list[dict]:
    return [r for g in yaml.safe_load((PROM / "alerts.yml").read_text())["groups"] for r in g["rules"]]


def metric_names(expr: str) -> set[str]:
    """xstreamvggt_* series names in an expression (label values in quotes excluded)."""
    return set(_METRIC.findall(re.sub(r'"[^"]*"', '""', expr)))


# --- Prometheus -----------------------------------------------------------------------------

def test_prometheus_config_is_valid():
    proc = _run("check", "config", str(PROM / "prometheus.yml"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS" in proc.stdout + proc.stderr


def test_kubernetes_prometheus_config_is_valid(tmp_path):
    """Checked as is; Debian's promtool is built without Kubernetes discovery, so there the
    same job is checked with a static target in place of kubernetes_sd_configs."""
    src = PROM / "prometheus-kubernetes.yml"
    proc = _run("check", "config", str(src))
    if proc.returncode != 0 and "kubernetes_sd_configs not found" in proc.stdout + proc.stderr:
        config = yaml.safe_load(src.read_text())
        for job in config["scrape_configs"]:
            assert job.pop("kubernetes_sd_configs") == [{"role": "pod"}]
            job["static_configs"] = [{"targets": ["10.0.0.1:9100"]}]
        (tmp_path / "alerts.yml").write_text((PROM / "alerts.yml").read_text())
        (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
        proc = _run("check", "config", str(tmp_path / "prometheus.yml"))
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_alert_rules_are_valid():
    proc = _run("check", "rules", str(PROM / "alerts.yml"))
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_alert_rules_unit_tests_pass():
    proc = _run("test", "rules", "alerts_test.yml", cwd=PROM)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS" in proc.stdout


def test_every_alert_has_a_firing_unit_test():
    tests = yaml.safe_load((PROM / "alerts_test.yml").read_text())["tests"]
    fired = {case["alertname"] for t in tests for case in t["alert_rule_test"] if case["exp_alerts"]}
    names = {r["alert"] for r in alert_rules()}
    assert {"XStreamVGGTMemoryCapacityHigh", "XStreamVGGTSessionCapacityHigh", "XStreamVGGTLatencyP95High",
            "XStreamVGGTAdmissionRejectionsRising", "XStreamVGGTNoFramesProcessed", "XStreamVGGTDown",
            "XStreamVGGTNoReplicaUp", "XStreamVGGTDeviceMemoryOverPlan"} <= names
    assert names <= fired, names - fired


def test_unit_tests_would_catch_a_broken_threshold(tmp_path):
    """Mutation check: with the capacity threshold moved to 99%, the unit tests fail."""
    (tmp_path / "alerts.yml").write_text((PROM / "alerts.yml").read_text().replace(") > 0.9\n", ") > 0.99\n"))
    (tmp_path / "alerts_test.yml").write_text((PROM / "alerts_test.yml").read_text())
    proc = _run("test", "rules", "alerts_test.yml", cwd=tmp_path)
    assert proc.returncode != 0 and "XStreamVGGTMemoryCapacityHigh" in proc.stdout + proc.stderr


# --- Grafana dashboard ---------------------------------------------------------------------

def test_dashboard_expressions_parse(tmp_path):
    exprs = dashboard_exprs()
    rules = {"groups": [{"name": "dashboard", "rules": [
        {"record": f"dashboard:expr_{i}", "expr": e} for i, (_, e) in enumerate(exprs)]}]}
    path = tmp_path / "dashboard_rules.yml"
    path.write_text(yaml.safe_dump(rules))
    proc = _run("check", "rules", str(path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{len(exprs)} rules found" in proc.stdout


def test_promtool_parse_check_catches_a_bad_expression(tmp_path):
    path = tmp_path / "bad.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "g", "rules": [
        {"record": "r", "expr": "histogram_quantile(0.95, sum by (le) (rate(x_bucket[5m]))"}]}]}))
    assert _run("check", "rules", str(path)).returncode != 0


def test_dashboard_shows_what_operators_need():
    used = {}
    for title, expr in dashboard_exprs():
        used.setdefault(title, set()).update(metric_names(expr))
    everything = set().union(*used.values())
    need = {
        "xstreamvggt_sessions_active", "xstreamvggt_sessions_capacity", "xstreamvggt_cache_reserved_bytes",
        "xstreamvggt_capacity_bytes", "xstreamvggt_device_memory_allocated_bytes",
        "xstreamvggt_frames_processed_total", "xstreamvggt_end_to_end_latency_seconds_bucket",
        "xstreamvggt_batch_size_sum", "xstreamvggt_batch_size_count", "xstreamvggt_admission_rejections_total",
        "xstreamvggt_frames_dropped_total",
    }
    assert need <= everything, need - everything
    latency = " ".join(e for t, e in dashboard_exprs() if t.startswith("End-to-end latency"))
    for q in ("0.5", "0.95", "0.99"):
        assert f"histogram_quantile({q}," in latency
    rejections = next(e for t, e in dashboard_exprs() if t.startswith("Admission rejections"))
    assert "by (reason)" in rejections
    dash = json.loads(DASHBOARD.read_text())
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)), "panel ids are unique"


def test_every_query_uses_the_datasource_variable():
    """A standard datasource variable (type prometheus) that every panel, every query and the
    Replica variable use: the dashboard works with whatever uid the operator's Prometheus has."""
    dash = json.loads(DASHBOARD.read_text())
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    (ds_var,) = [v for v in variables.values() if v["type"] == "datasource"]
    assert ds_var["query"] == "prometheus" and not ds_var.get("includeAll"), ds_var
    uid = "${" + ds_var["name"] + "}"
    used = [("variable " + v["name"], v["datasource"]) for v in variables.values() if v["type"] == "query"]
    for p in dash["panels"]:
        if p["type"] != "row":
            used.append((p["title"], p["datasource"]))
        used += [(f"{p['title']} {t['refId']}", t["datasource"]) for t in p.get("targets", [])]
    assert len(used) > len(dash["panels"])
    wrong = [(where, ds) for where, ds in used if ds != {"type": "prometheus", "uid": uid}]
    assert not wrong, wrong
    assert "xsv-prometheus" not in DASHBOARD.read_text(), "no datasource uid pinned anywhere"


def test_process_panels_show_only_server_processes():
    """process_* series come from every target (Prometheus scrapes itself too): the Process panels
    keep those of targets that export the server's own series."""
    dash = json.loads(DASHBOARD.read_text())
    exprs = [(p["title"], t["expr"]) for p in dash["panels"] for t in p.get("targets", []) if "process_" in t["expr"]]
    assert {title for title, _ in exprs} == {"Process CPU", "Process memory (resident)"}, exprs
    for title, expr in exprs:
        assert re.search(r"\band on \(job, instance\) xstreamvggt_[a-z_]+$", expr), f"{title}: {expr}"


def test_batch_size_is_not_an_interpolated_quantile():
    """Batch sizes are integers: histogram_quantile interpolates within a bucket (0.95 when every
    batch is 1); the panel shows the exact mean, sum / count."""
    (panel,) = [p for p in json.loads(DASHBOARD.read_text())["panels"] if p["title"] == "Batch size"]
    exprs = [t["expr"] for t in panel["targets"]]
    assert not any("histogram_quantile" in e or "_bucket" in e for e in exprs), exprs
    for e in exprs:
        assert re.fullmatch(r"sum\(rate\(xstreamvggt_batch_size_sum\{[^}]*\}\[[^]]*\]\)\)( by \(instance\))? / "
                            r"sum\(rate\(xstreamvggt_batch_size_count\{[^}]*\}\[[^]]*\]\)\)( by \(instance\))?", e), e
    assert "p95" not in panel["description"]


def test_rejection_reasons_are_all_explained():
    """The rejections panel names every reason the server counts; docs/deploy.md's alert table
    names every reason the alert counts (alerts.yml)."""
    from xstreamvggt_server.metrics import REJECTION_REASONS

    (panel,) = [p for p in json.loads(DASHBOARD.read_text())["panels"] if p["title"].startswith("Admission rejections")]
    words = set(re.findall(r"[a-z_]+", panel["description"]))
    assert set(REJECTION_REASONS) <= words, set(REJECTION_REASONS) - words
    (rule,) = [r for r in alert_rules() if r["alert"] == "XStreamVGGTAdmissionRejectionsRising"]
    alerting = set(re.search(r'reason=~"([^"]+)"', rule["expr"]).group(1).split("|"))
    assert "sessions" in alerting and alerting <= set(REJECTION_REASONS), alerting
    (row,) = [line for line in (REPO / "docs" / "deploy.md").read_text().splitlines()
              if line.startswith("| `XStreamVGGTAdmissionRejectionsRising`")]
    documented = set(re.findall(r"`([a-z_]+)`", row))
    assert documented == alerting, (documented, alerting)
    dashboard_section = (REPO / "docs" / "deploy.md").read_text().split("## The dashboard", 1)[1].split("\n## ", 1)[0]
    assert set(REJECTION_REASONS) <= set(re.findall(r"`([a-z_]+)`", dashboard_section))


def test_gauge_ratios_never_divide_by_zero():
    """A ratio over a gauge (capacity, slots) must guard its denominator with `> 0`: a replica
    that has not measured its capacity yet exports 0, and x / 0 shows as +Inf in a panel or
    fires an alert. Ratios of rates are exempt (0 / 0 is NaN: no data, no alert)."""
    rules = yaml.safe_load((PROM / "alerts.yml").read_text())["groups"]
    exprs = dashboard_exprs() + [(r["alert"], r["expr"]) for g in rules for r in g["rules"]]
    for title, expr in exprs:
        flat = " ".join(expr.split())
        for denominator in flat.split(" / ")[1:]:
            if "rate(" not in denominator.split(")")[0]:
                assert re.match(r"\(.*> 0\)", denominator), f"{title}: unguarded division in {flat}"


# --- against a live server: its real /metrics, scraped by a real Prometheus ------------------

def _load_scaleout():
    import importlib.util
    import sys

    path = REPO / "deploy" / "local" / "scaleout.py"
    spec = importlib.util.spec_from_file_location("xsv_scaleout", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["xsv_scaleout"] = mod
    spec.loader.exec_module(mod)
    return mod


class _Camera:
    """One open session on the live server, sending tiny raw frames on demand."""

    def __init__(self, addr: str) -> None:
        import queue

        import grpc

        from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc

        self.pb = pb
        self.channel = grpc.insecure_channel(addr)
        self.requests: queue.Queue = queue.Queue()
        self.requests.put(pb.ClientMessage(open=pb.SessionOpen(
            frame_width=28, frame_height=28, resize_mode=pb.RESIZE_MODE_NONE, outputs=[pb.OUTPUT_CAMERA])))
        self.call = pb_grpc.ReconstructionStub(self.channel).Stream(iter(self.requests.get, None), timeout=120)
        self.replies = iter(self.call)
        assert next(self.replies).WhichOneof("kind") == "accepted"
        self.seq = 0

    def frames(self, n: int) -> None:
        import numpy as np

        for _ in range(n):
            self.seq += 1
            rgb = np.full((28, 28, 3), self.seq % 256, np.uint8)
            self.requests.put(self.pb.ClientMessage(frame=self.pb.Frame(
                sequence_number=self.seq, raw=self.pb.RawImage(data=rgb.tobytes(), width=28, height=28))))
            assert next(self.replies).WhichOneof("kind") == "result"

    def close(self) -> None:
        self.call.cancel()
        self.channel.close()


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    """A real `xstreamvggt serve` (tiny random model) with one open session that has streamed
    frames, and a refused session, so that every series has samples."""
    import grpc

    scaleout = _load_scaleout()
    work = tmp_path_factory.mktemp("live")
    server = scaleout.start_replica("server", work, ["--random-model", "tiny", "--max-sessions", "1",
                                                     "--retry-after", "0.05"])
    camera = _Camera(server.addr)
    try:
        camera.frames(3)
        with pytest.raises(grpc.RpcError):
            _Camera(server.addr)  # max sessions 1: refused, counted by reason
        yield server, camera, work
    finally:
        camera.close()
        server.stop()


def _scrape(url: str) -> str:
    import urllib.request

    return urllib.request.urlopen(url, timeout=10).read().decode()


def test_live_metrics_pass_promtool(live_server):
    server, _, work = live_server
    text = _scrape(server.metrics_url)
    proc = subprocess.run([_promtool(), "check", "metrics"], input=text, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_dashboard_and_alerts_name_only_exported_metrics(live_server):
    from prometheus_client.parser import text_string_to_metric_families

    server, _, _ = live_server
    exported = {s.name for fam in text_string_to_metric_families(_scrape(server.metrics_url)) for s in fam.samples}
    queried = set().union(*(metric_names(e) for _, e in dashboard_exprs()))
    alerting = set().union(*(metric_names(r["expr"]) for r in alert_rules()))
    assert queried - exported == set(), f"dashboard queries series the server does not export: {queried - exported}"
    assert alerting - exported == set(), f"alerts use series the server does not export: {alerting - exported}"
    # and the contract's names (COMMON.md) are all there
    assert {"xstreamvggt_sessions_active", "xstreamvggt_frames_processed_total",
            "xstreamvggt_end_to_end_latency_seconds_bucket", "xstreamvggt_batch_size_bucket"} <= exported


def test_real_prometheus_evaluates_dashboard_and_alerts(live_server, tmp_path):
    """Prometheus scrapes the live server every second with the alert rules loaded; every
    dashboard query then runs without error and the main panels show the traffic."""
    exe = shutil.which("prometheus")
    if exe is None:
        pytest.skip("prometheus not installed (Debian package prometheus, installed by .ci/run)")
    import urllib.parse
    import urllib.request

    scaleout = _load_scaleout()
    server, camera, _ = live_server
    config = {
        "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
        "rule_files": [str(PROM / "alerts.yml")],
    }
    port = scaleout.free_port()
    # as deploy/prometheus/prometheus.yml: the server's job and Prometheus' own
    config["scrape_configs"] = [
        {"job_name": "xstreamvggt", "static_configs": [{"targets": [f"127.0.0.1:{server.metrics_port}"]}]},
        {"job_name": "prometheus", "static_configs": [{"targets": [f"127.0.0.1:{port}"]}]}]
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
    log = open(tmp_path / "prometheus.log", "wb")
    proc = subprocess.Popen([exe, f"--config.file={tmp_path / 'prometheus.yml'}",
                             f"--storage.tsdb.path={tmp_path / 'data'}", f"--web.listen-address=127.0.0.1:{port}"],
                            stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}/api/v1"

    def api(path: str, **params) -> dict:
        url = f"{base}/{path}" + (f"?{urllib.parse.urlencode(params)}" if params else "")
        with urllib.request.urlopen(url, timeout=10) as r:
            body = json.loads(r.read())
        assert body["status"] == "success", body
        return body["data"]

    def instant(expr: str) -> list:
        return api("query", query=expr)["result"]

    try:
        def scraped_enough() -> bool:
            try:
                camera.frames(2)  # keep frames flowing between scrapes
                res = instant('count_over_time(up{job="xstreamvggt"}[1m])')
                return bool(res) and float(res[0]["value"][1]) >= 4
            except OSError:
                return False

        scaleout.wait_until(scraped_enough, 60, "prometheus scraping the server", proc, tmp_path / "prometheus.log")
        results = {}
        for title, expr in dashboard_exprs():
            results.setdefault(title, []).append(instant(expr))

        def value(title: str, i: int = 0) -> float:
            series = results[title][i]
            assert series, f"{title!r} query {i} returned nothing"
            return sum(float(s["value"][1]) for s in series)

        assert value("Sessions active") == 1
        assert value("Sessions active vs capacity", 1) == 1  # capacity = --max-sessions
        assert value("Frames per second") > 0
        assert 0 < value("p95 latency") < 30
        assert value("Batch size") == 1 and value("Batch size", 1) == 1  # one session: every batch is 1 frame
        assert instant('count(process_resident_memory_bytes{job="prometheus"})'), "Prometheus' own process is there"
        for title in ("Process CPU", "Process memory (resident)"):
            instances = {s["metric"]["instance"] for s in results[title][0]}
            assert instances == {f"127.0.0.1:{server.metrics_port}"}, (title, instances)
        assert value("Session memory: reserved vs capacity") > 0
        memory = "Device memory: allocated, reserved, planned"
        assert 0 < value(memory) <= value(memory, 1) <= value(memory, 2)  # allocated <= reserved <= the plan
        rejected = {s["metric"]["reason"]: float(s["value"][1]) for s in results["Admission rejections by reason"][0]}
        assert set(rejected) == {"sessions", "compute", "memory", "session_bytes", "client_quota", "draining",
                                 "queue_full", "queue_timeout", "invalid", "unopened",
                                 "grpc_concurrency"}

        # every alert rule evaluates cleanly against real series; none fires on a healthy server
        def rules_evaluated() -> bool:
            rules = [r for g in api("rules")["groups"] for r in g["rules"]]
            return len(rules) == len(alert_rules()) and all(r.get("lastEvaluation", "").startswith("20")
                                                            and r["health"] == "ok" for r in rules)

        scaleout.wait_until(rules_evaluated, 20, "alert rules evaluated")
        firing = [a["labels"]["alertname"] for a in api("alerts")["alerts"]]
        assert "XStreamVGGTNoFramesProcessed" not in firing and "XStreamVGGTDown" not in firing
    finally:
        proc.terminate()
        proc.wait(20)
        log.close()


def test_dashboard_layout_has_no_overlapping_panels():
    dash = json.loads(DASHBOARD.read_text())
    cells = set()
    for p in dash["panels"]:
        g = p["gridPos"]
        assert g["x"] >= 0 and g["w"] >= 1 and g["x"] + g["w"] <= 24, p["title"]
        for x in range(g["x"], g["x"] + g["w"]):
            for y in range(g["y"], g["y"] + g["h"]):
                assert (x, y) not in cells, f"{p['title']!r} overlaps another panel at {(x, y)}"
                cells.add((x, y))
    for p in dash["panels"]:
        if p["type"] != "row":
            assert p.get("description") and p["fieldConfig"]["defaults"].get("unit"), p["title"]
