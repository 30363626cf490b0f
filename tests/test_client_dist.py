"""The client as its own distribution (`pip install ./client`): torch-free, and the same code and
outputs as `xstreamvggt stream`.

The slow test installs it alone in a fresh venv, checks that torch is absent there, and streams the
nine example photos through a real loopback server (started from this venv) with its
`xstreamvggt-client` command."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

import numpy as np
import pytest

from conftest import EXAMPLE_BUILDING, REPO, TINY

CLIENT = REPO / "client"


def _client_imports() -> dict[str, set[str]]:
    """Top-level module names each client source file imports (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for path in CLIENT.rglob("*.py"):
        if "build" in path.relative_to(CLIENT).parts:
            continue
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        found[str(path.relative_to(CLIENT))] = names
    return found


def test_the_client_package_imports_neither_torch_nor_the_library():
    imports = _client_imports()
    assert len(imports) > 20 and "cli.py" in imports and "v1/wire.py" in imports
    bad = {f: n & {"torch", "xstreamvggt", "xstreamvggt_server", "scipy"} for f, n in imports.items()}
    assert not any(bad.values()), {f: n for f, n in bad.items() if n}


def test_the_distribution_metadata():
    meta = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]
    import xstreamvggt_client

    assert meta["name"] == "xstreamvggt-client" and meta["version"] == xstreamvggt_client.__version__
    deps = " ".join(meta["dependencies"])
    assert "torch" not in deps and "torch" not in str(meta["optional-dependencies"])
    assert meta["scripts"]["xstreamvggt-client"] == "xstreamvggt_client.cli:main"
    # the committed stubs' own version checks are the floors
    pb2 = (CLIENT / "v1" / "reconstruction_pb2.py").read_text()
    grpc_stub = (CLIENT / "v1" / "reconstruction_pb2_grpc.py").read_text()
    major, minor, patch = (pb2.split("Domain.PUBLIC,")[1].split("''")[0].replace("\n", "").replace(" ", "")
                           .split(",")[:3])
    assert f"protobuf>={major}.{minor}.{patch},<{int(major) + 1}" in meta["dependencies"]
    grpc_version = grpc_stub.split("GRPC_GENERATED_VERSION = '")[1].split("'")[0]
    assert f"grpcio>={grpc_version}" in meta["dependencies"]


def test_numpy_geometry_equals_the_library_one():
    torch = pytest.importorskip("torch")
    from xstreamvggt import geometry as lib
    from xstreamvggt_client import geometry as cli

    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = lib.quaternion_to_rotation(torch.from_numpy(q)).numpy()
    R[:4] = np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)  # 180° turns, identity
    np.testing.assert_allclose(cli.rotation_to_quaternion(R), lib.rotation_to_quaternion(torch.from_numpy(R)).numpy(),
                               atol=1e-12)
    ext = np.concatenate([R[4:12], rng.normal(size=(8, 3, 1))], axis=-1)
    np.testing.assert_allclose(cli.camera_to_world(ext), lib.camera_to_world(ext), atol=1e-12)
    depth = rng.uniform(0.5, 3, size=(8, 6, 7)).astype(np.float32)
    K = np.tile(np.array([[5.0, 0, 3], [0, 6, 2.5], [0, 0, 1]], np.float32), (8, 1, 1))
    np.testing.assert_allclose(cli.unproject_depth(depth, ext.astype(np.float32), K),
                               lib.unproject_depth(depth, ext.astype(np.float32), K), rtol=1e-5, atol=1e-5)


def _fresh_client_venv(tmp: Path) -> Path:
    """A new venv with only the client distribution in it; its python."""
    src = tmp / "client-src"  # a copy, so the build's build/ and egg-info stay out of the repo
    shutil.copytree(CLIENT, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    wheels = tmp / "wheels"
    # The wheel is built here without network (setuptools from this venv); its dependencies come
    # from pip's configured index / wheel cache.
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(src),
                    "-w", str(wheels)], check=True, timeout=120)
    (wheel,) = wheels.glob("xstreamvggt_client-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", str(wheel)],
                   check=True, timeout=300)
    return python


@pytest.mark.slow
def test_the_client_alone_streams_the_photos_without_torch(tmp_path):
    from xstreamvggt.cli import main as cli
    from xstreamvggt_server.launcher import ServerProcess

    python = _fresh_client_venv(tmp_path)
    probe = subprocess.run([str(python), "-c", "import torch"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert probe.returncode != 0 and "No module named 'torch'" in probe.stderr
    probe = subprocess.run([str(python), "-c", "import xstreamvggt"], capture_output=True, text=True, timeout=60,
                           cwd=tmp_path)
    assert probe.returncode != 0  # nothing of the library came along

    command = python.parent / "xstreamvggt-client"
    flags = ["--size", "126", "--no-progress", "--voxel-size", "0.05"]
    with ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                              "--metrics-port", "off", "--device", "cpu"], timeout_s=120, cwd=REPO) as server:
        run = subprocess.run([str(command), "stream", str(EXAMPLE_BUILDING), "--server", server.address,
                              "--out", str(tmp_path / "alone"), *flags],
                             capture_output=True, text=True, timeout=180, cwd=tmp_path)
        assert run.returncode == 0, run.stderr
        assert "Traceback" not in run.stderr and "9 frames" in run.stderr
        info = subprocess.run([str(command), "info", "--server", server.address], capture_output=True, text=True,
                              timeout=60)
        assert info.returncode == 0 and '"sessions_capacity"' in info.stdout, info.stderr
        # the library's `xstreamvggt stream` is the same code: the same outputs
        assert cli(["stream", str(EXAMPLE_BUILDING), "--server", server.address, "--out", str(tmp_path / "lib"),
                    *flags]) == 0

    alone, lib = np.load(tmp_path / "alone" / "results.npz"), np.load(tmp_path / "lib" / "results.npz")
    assert alone["depth"].shape == (9, 98, 126, 1) and alone["images"].shape == (9, 3, 98, 126)
    for key in ("depth", "world_points", "extrinsic", "intrinsic", "images"):
        np.testing.assert_array_equal(alone[key], lib[key], err_msg=key)
    for name in ("scene.ply", "scene.glb", "trajectory.txt", "colmap/cameras.txt"):
        assert (tmp_path / "alone" / name).read_bytes() == (tmp_path / "lib" / name).read_bytes(), name
    assert len((tmp_path / "alone" / "trajectory.txt").read_text().splitlines()) == 9


def test_the_library_commands_are_the_client_ones(capsys):
    from xstreamvggt.cli import bench_client, main as lib_main, stream
    from xstreamvggt_client import cli

    assert stream.run is cli.run_stream and bench_client.run is cli.run_bench
    helps = []
    for main, argv in ((lib_main, ["stream", "--help"]), (cli.main, ["stream", "--help"]),
                       (lib_main, ["bench-client", "--help"]), (cli.main, ["bench", "--help"])):
        with pytest.raises(SystemExit):
            main(argv)
        helps.append(capsys.readouterr().out.split("\n\n", 1)[1])  # after the usage lines (they name the program)
    assert helps[0] == helps[1] and "--foxglove" in helps[0] and helps[2] == helps[3]
