"""Kubernetes manifests: valid against the Kubernetes API schemas (offline, strict), one GPU per
pod, native gRPC probes, a preStop drain that fits in the termination grace, headless Service,
PodDisruptionBudget, Prometheus scrape annotations."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.deploy  # deployment artifacts and tools (each test skips without its tool)

REPO = Path(__file__).resolve().parents[1]
K8S = REPO / "deploy" / "k8s"
KUBERNETES_VERSION = "1.29.0"  # oldest version we support: native gRPC probes are GA since 1.27


def _resources() -> dict[str, dict]:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    out = {}
    for name in kustomization["resources"]:
        for doc in yaml.safe_load_all((K8S / name).read_text()):
            # the server's objects by kind; the others (the Redis snapshot store) by kind/name
            key = doc["kind"] if doc["kind"] not in out else f"{doc['kind']}/{doc['metadata']['name']}"
            out[key] = doc
    return out


@pytest.fixture(scope="module")
def res() -> dict[str, dict]:
    return _resources()


def test_kustomization_lists_every_manifest():
    listed = set(yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"])
    on_disk = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert listed == on_disk


@pytest.mark.parametrize("version", [KUBERNETES_VERSION, "latest"])
def test_manifests_validate_strictly(res, version):
    kv = pytest.importorskip("kubernetes_validate", reason="kubernetes-validate is in the dev extra")
    version = kv.latest_version() if version == "latest" else version
    failures = []
    for kind, doc in res.items():
        try:
            kv.validate(doc, version, strict=True)
        except kv.ValidationError as e:
            failures.append(f"{kind}: {str(e).splitlines()[0]}")
    assert not failures, failures


def test_strict_validation_rejects_a_typo(res):
    kv = pytest.importorskip("kubernetes_validate", reason="kubernetes-validate is in the dev extra")
    import copy

    bad = copy.deepcopy(res["Deployment"])
    bad["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["grcp"] = {"port": 50051}
    with pytest.raises(kv.ValidationError):
        kv.validate(bad, KUBERNETES_VERSION, strict=True)


def _container(res) -> dict:
    return res["Deployment"]["spec"]["template"]["spec"]["containers"][0]


def _arg(args: list[str], flag: str) -> str:
    return args[args.index(flag) + 1]


def test_one_gpu_per_pod(res):
    c = _container(res)
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert "nvidia.com/gpu" not in c["resources"].get("requests", {}) or c["resources"]["requests"][
        "nvidia.com/gpu"] == 1


def test_native_grpc_probes_on_the_health_port(res):
    """Probes go to the probe-only --health-port (its own threads: streams cannot starve it)."""
    c = _container(res)
    grpc_port = _arg(c["args"], "--port")
    health_port = _arg(c["args"], "--health-port")
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert str(ports["grpc"]) == grpc_port and str(ports["health"]) == health_port != grpc_port
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == int(health_port), probe
        assert set(c[probe]) & {"exec", "httpGet", "tcpSocket"} == set(), probe


def test_drain_fits_in_the_termination_grace(res):
    """preStop delay + server drain grace < terminationGracePeriodSeconds, and liveness does
    not kill a draining (NOT_SERVING) pod before its grace is over."""
    spec = res["Deployment"]["spec"]["template"]["spec"]
    c = _container(res)
    hook = c["lifecycle"]["preStop"]["exec"]["command"]
    assert hook[:2] == ["python", "/usr/local/bin/xsv-prestop"]
    delay, hook_timeout = float(_arg(hook, "--delay")), float(_arg(hook, "--timeout"))
    drain = float(_arg(c["args"], "--drain-grace"))
    grace = spec["terminationGracePeriodSeconds"]
    assert hook_timeout > drain
    assert delay + drain < grace and delay + hook_timeout <= grace
    live = c["livenessProbe"]
    assert live["periodSeconds"] * live["failureThreshold"] > drain
    from xstreamvggt_server.config import ServerConfig

    assert grace > delay + ServerConfig().drain_grace_s, "also with the server's default drain grace"


def test_grace_leaves_room_for_the_shutdown_after_the_drain(res):
    """When the drain grace runs out the server still stops gRPC (waits up to grace + 5 s) and
    joins its handler threads (up to 5 s): the hook must wait that long and the kubelet must not
    SIGKILL the pod before, or sessions miss their final DRAIN status."""
    spec = res["Deployment"]["spec"]["template"]["spec"]
    c = _container(res)
    hook = c["lifecycle"]["preStop"]["exec"]["command"]
    delay, hook_timeout = float(_arg(hook, "--delay")), float(_arg(hook, "--timeout"))
    drain = float(_arg(c["args"], "--drain-grace"))
    shutdown_after_grace = 5.5 + 5.0
    assert hook_timeout >= drain + shutdown_after_grace + 2
    assert spec["terminationGracePeriodSeconds"] >= delay + drain + shutdown_after_grace + 5


def test_readiness_tolerates_one_slow_check(res):
    """A single timed-out health check (GIL or GPU contention under load) must not drop a pod
    from the headless Service's DNS: readiness needs consecutive misses."""
    ready = _container(res)["readinessProbe"]
    assert ready["failureThreshold"] >= 2 and ready["timeoutSeconds"] < ready["periodSeconds"], ready


def test_pod_gets_no_api_token_or_service_env(res):
    spec = res["Deployment"]["spec"]["template"]["spec"]
    assert spec["automountServiceAccountToken"] is False and spec["enableServiceLinks"] is False


def test_hf_cache_volume_is_not_rechowned_on_every_start(res):
    """fsGroup makes the PVC writable for uid 10001; OnRootMismatch keeps the kubelet from
    walking every file of a multi-GB weights cache on each pod start."""
    sc = res["Deployment"]["spec"]["template"]["spec"]["securityContext"]
    assert sc["fsGroup"] == sc["runAsGroup"] and sc["fsGroupChangePolicy"] == "OnRootMismatch", sc


def test_runs_as_the_image_user_without_root(res):
    spec = res["Deployment"]["spec"]["template"]["spec"]
    assert spec["securityContext"]["runAsNonRoot"] is True
    assert spec["securityContext"]["runAsUser"] == 10001  # the Dockerfile's APP_UID
    dockerfile = (REPO / "deploy" / "docker" / "Dockerfile").read_text()
    assert "ARG APP_UID=10001" in dockerfile
    assert _container(res)["securityContext"]["allowPrivilegeEscalation"] is False


def test_headless_service_selects_the_pods(res):
    svc, dep = res["Service"], res["Deployment"]
    assert svc["spec"]["clusterIP"] == "None"
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert svc["spec"]["selector"].items() <= labels.items()
    names = {p["name"]: p["containerPort"] for p in _container(res)["ports"]}
    for port in svc["spec"]["ports"]:
        assert port["targetPort"] in names and names[port["targetPort"]] == port["port"]


def test_disruption_budget_and_rollout_keep_capacity(res):
    pdb, dep = res["PodDisruptionBudget"], res["Deployment"]
    assert pdb["spec"]["maxUnavailable"] == 1
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert dep["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"] == 0


def test_prometheus_scrape_annotations_point_at_the_metrics_port(res):
    ann = res["Deployment"]["spec"]["template"]["metadata"]["annotations"]
    c = _container(res)
    assert ann["prometheus.io/scrape"] == "true"
    assert ann["prometheus.io/port"] == _arg(c["args"], "--metrics-port")
    assert ann["prometheus.io/path"] == "/metrics"
    prom = yaml.safe_load((REPO / "deploy" / "prometheus" / "prometheus-kubernetes.yml").read_text())
    job = prom["scrape_configs"][0]
    assert job["kubernetes_sd_configs"] == [{"role": "pod"}]
    keep = {tuple(r["source_labels"]): r["regex"] for r in job["relabel_configs"] if r.get("action") == "keep"}
    assert keep[("__meta_kubernetes_pod_annotation_prometheus_io_scrape",)] == "true"
    assert keep[("__meta_kubernetes_pod_label_app_kubernetes_io_name",)] == \
        res["Deployment"]["spec"]["template"]["metadata"]["labels"]["app.kubernetes.io/name"]


def test_weights_come_from_a_volume(res):
    spec = res["Deployment"]["spec"]["template"]["spec"]
    mounts = {m["mountPath"]: m["name"] for m in _container(res)["volumeMounts"]}
    vols = {v["name"]: v for v in spec["volumes"]}
    hf = vols[mounts["/var/cache/huggingface"]]
    assert hf["persistentVolumeClaim"]["claimName"] == res["PersistentVolumeClaim"]["metadata"]["name"]


def test_pods_serve_bfloat16(res):
    """The GPU sizing in docs/deploy.md (484 default sessions on 80 GB; 270 in float32) assumes
    bfloat16; `xstreamvggt serve` parses the container's args."""
    import argparse

    from xstreamvggt.cli import serve

    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", *_container(res)["args"]])
    assert _arg(_container(res)["args"], "--dtype") == "bfloat16" and args.dtype == "bfloat16"
