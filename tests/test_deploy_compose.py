"""Compose stack: valid against the Compose Specification schema (offline), one GPU reserved,
Prometheus scraping the server's metrics port, Grafana provisioned with the dashboard."""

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
DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "compose" / "compose.yaml"
SCHEMA = DEPLOY / "compose" / "schema" / "compose_spec.json"
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def _interpolate(node):
    """Compose's ${VAR:-default} interpolation with every variable unset (its defaults)."""
    if isinstance(node, dict):
        return {k: _interpolate(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_interpolate(v) for v in node]
    if isinstance(node, str):
        return _VAR.sub(lambda m: m.group(2) or "", node)
    return node


@pytest.fixture(scope="module")
def compose() -> dict:
    return _interpolate(yaml.safe_load(COMPOSE.read_text()))


def _validator():
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the dev extra")
    return jsonschema.Draft7Validator(json.loads(SCHEMA.read_text()))


def test_valid_against_compose_spec_schema(compose):
    errors = sorted(e.message for e in _validator().iter_errors(compose))
    assert not errors, errors


def test_schema_check_catches_mistakes(compose):
    """The schema is strict enough to matter: a misspelt key is an error."""
    import copy

    bad = copy.deepcopy(compose)
    bad["services"]["server"]["deploy"]["resources"]["reservations"]["devices"][0]["cuont"] = 1
    bad["services"]["grafana"]["volumess"] = []
    messages = [e.message for e in _validator().iter_errors(bad)]
    assert any("cuont" in m for m in messages) and any("volumess" in m for m in messages), messages


def test_docker_compose_config():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (Debian package docker-compose); the schema test still ran")
    proc = subprocess.run([exe, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True,
                          timeout=60, cwd=COMPOSE.parent)
    assert proc.returncode == 0, proc.stderr


def test_server_reserves_one_gpu_and_drains_on_stop(compose):
    server = compose["services"]["server"]
    devices = server["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    assert server["build"]["dockerfile"] == "deploy/docker/Dockerfile"
    assert (COMPOSE.parent / server["build"]["context"]).resolve() == REPO
    grace = int(server["stop_grace_period"].rstrip("s"))
    from xstreamvggt_server.config import ServerConfig

    assert grace > ServerConfig().drain_grace_s, "docker stop must outlast the server's drain"
    # weights come from volumes, never from the image
    targets = [v.split(":")[1] for v in server["volumes"]]
    assert "/var/cache/huggingface" in targets and "/models" in targets


def _flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_prometheus_scrapes_the_server_metrics_port(compose):
    server, prom = compose["services"]["server"], compose["services"]["prometheus"]
    metrics_port = _flag(server["command"], "--metrics-port")
    mounts = {v.split(":")[1]: (COMPOSE.parent / v.split(":")[0]).resolve() for v in prom["volumes"]
              if v.startswith(".")}
    config_path = mounts["/etc/prometheus/prometheus.yml"]
    assert config_path.is_file() and mounts["/etc/prometheus/alerts.yml"].is_file()
    config = yaml.safe_load(config_path.read_text())
    job = next(j for j in config["scrape_configs"] if j["job_name"] == "xstreamvggt")
    assert job["static_configs"][0]["targets"] == [f"server:{metrics_port}"]
    assert config["rule_files"] == ["alerts.yml"]


def test_published_prometheus_has_no_unauthenticated_admin_endpoints(compose):
    """Prometheus' port is published on the host; --web.enable-lifecycle / --web.enable-admin-api
    would let anyone who reaches it POST /-/quit or delete the TSDB."""
    prom = compose["services"]["prometheus"]
    assert prom["ports"], "the stack publishes Prometheus"
    flags = " ".join(prom["command"])
    assert "--web.enable-lifecycle" not in flags and "--web.enable-admin-api" not in flags, flags


def test_grafana_is_provisioned_with_datasource_and_dashboard(compose):
    grafana = compose["services"]["grafana"]
    mounts = {v.split(":")[1]: (COMPOSE.parent / v.split(":")[0]).resolve() for v in grafana["volumes"]
              if v.startswith(".")}
    prov = mounts["/etc/grafana/provisioning"]
    ds = yaml.safe_load((prov / "datasources" / "prometheus.yml").read_text())["datasources"][0]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"
    provider = yaml.safe_load((prov / "dashboards" / "xstreamvggt.yml").read_text())["providers"][0]
    dash_dir = provider["options"]["path"]
    assert mounts[dash_dir] == (DEPLOY / "grafana" / "dashboards").resolve()
    dashboard = json.loads((mounts[dash_dir] / "xstreamvggt.json").read_text())
    # every panel queries the dashboard's datasource variable (tests/test_deploy_observability.py),
    # which lists datasources of the provisioned one's type and starts on the default: this one
    (variable,) = [v for v in dashboard["templating"]["list"] if v["type"] == "datasource"]
    assert variable["query"] == ds["type"] and ds["isDefault"] is True, (variable, ds)
    uids = {t["datasource"]["uid"] for p in dashboard["panels"] for t in p.get("targets", [])}
    assert uids == {"${" + variable["name"] + "}"}, uids
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == f"{dash_dir}/xstreamvggt.json"


def _bind_mounts(service: dict) -> list[tuple[str, str]]:
    """(host path, container path) of a service's bind mounts (not named volumes)."""
    out = []
    for v in service.get("volumes", []):
        source, target = v.split(":")[:2]
        if source.startswith((".", "/", "~")):
            out.append((source, target))
    return out


def test_every_bind_mounted_host_folder_is_in_the_repository(compose):
    """A missing host path is created by the Docker daemon, owned by root (unreadable for uid
    10001 with a restrictive umask, and not where docs/deploy.md says to put checkpoints)."""
    mounts = [(name, src, dst) for name, svc in compose["services"].items() for src, dst in _bind_mounts(svc)]
    assert ("server", "./models", "/models") in mounts, mounts  # XSV_MODELS_DIR unset
    for name, src, dst in mounts:
        assert (COMPOSE.parent / src).resolve().exists(), f"{name}: {src} (mounted at {dst}) is not in the repository"


def test_the_models_folder_keeps_checkpoints_out_of_git():
    models = COMPOSE.parent / "models"
    assert (models / "README.md").is_file() and "XSV_CHECKPOINT=/models/" in (models / "README.md").read_text()
    git = shutil.which("git")
    if git is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")

    def ignored(name: str) -> bool:
        proc = subprocess.run([git, "check-ignore", "-q", str(models / name)], cwd=REPO, timeout=30)
        assert proc.returncode in (0, 1), proc
        return proc.returncode == 0

    assert ignored("checkpoints.pth") and ignored("model.safetensors")
    assert not ignored("README.md") and not ignored(".gitignore")


def test_server_runs_bfloat16(compose):
    """The GPU sizing in docs/deploy.md (484 default sessions on 80 GB) assumes bfloat16."""
    import argparse

    from xstreamvggt.cli import serve

    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", *compose["services"]["server"]["command"]])
    assert _flag(compose["services"]["server"]["command"], "--dtype") == "bfloat16" and args.dtype == "bfloat16"
