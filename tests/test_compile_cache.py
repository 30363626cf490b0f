"""`serve --compile-cache-dir`: torch.compile's artifacts in a directory that outlives the process, so that a
restarted server loads its compiled graphs instead of compiling them again (xstreamvggt/compile_cache.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from xstreamvggt.compile_cache import ENV, CacheCounts, check_cache_dir, use_compile_cache

# One process of a restart: point the cache at argv[1], compile a small module with inductor (kernels
# generated and compiled with the C++ toolchain, as the 1B step's on a CPU), print the lookups.
_COMPILE_ONCE = textwrap.dedent("""
    import json, sys
    import torch
    from xstreamvggt.compile_cache import CacheCounts, compile_cache_dir, use_compile_cache

    use_compile_cache(sys.argv[1])
    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Linear(16, 32), torch.nn.GELU(), torch.nn.Linear(32, 8))
    with torch.no_grad():
        out = torch.compile(module, backend="inductor")(torch.ones(4, 16))
        assert torch.allclose(out, module(torch.ones(4, 16)), atol=1e-5)
    print(json.dumps({"dir": compile_cache_dir(), **CacheCounts.now().as_dict()}))
""")


def _compile_in_a_new_process(directory) -> dict:
    proc = subprocess.run([sys.executable, "-c", _COMPILE_ONCE, str(directory)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_restarted_process_loads_what_the_first_one_compiled(tmp_path):
    """The first process compiles and stores the graph in the directory (misses); the second, a restart
    with the directory kept, finds it there (hits, no miss); a third with another directory compiles again."""
    kept = tmp_path / "compile-cache"  # created by use_compile_cache
    first = _compile_in_a_new_process(kept)
    assert first["dir"] == str(kept)
    assert first["fx_graph_misses"] >= 1 and first["autograd_misses"] >= 1, first
    assert first["fx_graph_hits"] == 0 and first["autograd_hits"] == 0, first
    assert any(p.is_file() for p in kept.rglob("*"))
    second = _compile_in_a_new_process(kept)
    assert second["autograd_hits"] >= 1 and second["autograd_misses"] == 0, second
    assert second["fx_graph_misses"] == 0, second
    other = _compile_in_a_new_process(tmp_path / "elsewhere")
    assert other["autograd_misses"] >= 1 and other["autograd_hits"] == 0, other


def test_cache_counts_are_differences_of_torchs_counters():
    from torch._dynamo.utils import counters

    before = CacheCounts.now()
    counters["inductor"]["fxgraph_cache_hit"] += 2
    counters["aot_autograd"]["autograd_cache_miss"] += 1
    try:
        assert CacheCounts.now().since(before) == CacheCounts(fx_graph_hits=2, autograd_misses=1)
    finally:
        counters["inductor"]["fxgraph_cache_hit"] -= 2
        counters["aot_autograd"]["autograd_cache_miss"] -= 1


def test_a_directory_that_cannot_hold_the_cache_is_refused(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="is not a directory"):
        check_cache_dir(a_file)
    with pytest.raises(ValueError, match="cannot be created"):
        check_cache_dir(a_file / "sub" / "dir")
    check_cache_dir(tmp_path / "new" / "dir")  # creatable: accepted, not created by the check
    assert not (tmp_path / "new").exists()
    with pytest.raises(ValueError):
        use_compile_cache(a_file)
    assert ENV not in os.environ  # a refused directory changes nothing
    # what the check cannot see (root where a file system refuses new directories): mkdir's error, as a
    # ValueError naming the directory, and still nothing changed
    monkeypatch.setattr("xstreamvggt.compile_cache.check_cache_dir", lambda path: None)
    with pytest.raises(ValueError, match=r"compile cache directory .*sub cannot be created: Not a directory"):
        use_compile_cache(a_file / "sub")
    assert ENV not in os.environ


def test_serve_flag_env_and_validation(monkeypatch, tmp_path):
    import argparse

    from xstreamvggt.cli import CLIError, serve

    def config(argv, env=None):
        for key, value in (env or {}).items():
            monkeypatch.setenv(key, value)
        parser = argparse.ArgumentParser()
        serve.register(parser.add_subparsers(dest="command"))
        return serve.config_from_args(parser.parse_args(["serve", "--random-model", "tiny", *argv]))

    for key in ("XSV_COMPILE", "XSV_COMPILE_CACHE_DIR"):
        monkeypatch.delenv(key, raising=False)
    assert config([]).compile_cache_dir is None
    cfg = config(["--compile", "--compile-cache-dir", str(tmp_path / "c")])
    assert cfg.compile and cfg.compile_cache_dir == tmp_path / "c"
    assert config([], env={"XSV_COMPILE_CACHE_DIR": str(tmp_path / "e")}).compile_cache_dir == tmp_path / "e"
    (tmp_path / "file").write_text("x")
    with pytest.raises(CLIError, match="--compile-cache-dir: .* is not a directory"):
        config(["--compile", "--compile-cache-dir", str(tmp_path / "file")])
    # without --compile nothing compiles, so the directory is not checked (the image sets one for everyone)
    assert config(["--compile-cache-dir", str(tmp_path / "file")]).compile_cache_dir == tmp_path / "file"


def test_compile_batch_sizes_flag_env_and_validation(monkeypatch):
    """--compile-batch-sizes (XSV_COMPILE_BATCH_SIZES): the batch sizes warmed at start, by default 1 and
    --max-batch-size (1 alone without batching); each must be a batch the worker can form."""
    import argparse

    from xstreamvggt.cli import CLIError, serve

    def config(argv, env=None):
        monkeypatch.delenv("XSV_COMPILE_BATCH_SIZES", raising=False)
        for key, value in (env or {}).items():
            monkeypatch.setenv(key, value)
        parser = argparse.ArgumentParser()
        serve.register(parser.add_subparsers(dest="command"))
        return serve.config_from_args(parser.parse_args(["serve", "--random-model", "tiny", *argv]))

    assert config(["--compile"]).warm_batch_sizes == (1, 8)
    assert config(["--compile", "--max-batch-size", "4"]).warm_batch_sizes == (1, 4)
    assert config(["--compile", "--no-batching"]).warm_batch_sizes == (1,)
    assert config(["--compile", "--compile-batch-sizes", "8,2,4,2"]).warm_batch_sizes == (2, 4, 8)
    assert config(["--compile"], env={"XSV_COMPILE_BATCH_SIZES": "1,3"}).warm_batch_sizes == (1, 3)
    with pytest.raises(CLIError, match=r"--compile-batch-sizes must lie in \[1, 8\] .*got 0, 9"):
        config(["--compile", "--compile-batch-sizes", "0,4,9"])
    with pytest.raises(CLIError, match=r"must lie in \[1, 1\] \(the largest batch the worker forms: 1 without "
                                       r"batching\), got 2"):
        config(["--compile", "--no-batching", "--compile-batch-sizes", "1,2"])
    with pytest.raises(SystemExit):  # argparse: "not a list of batch sizes: 'four' (e.g. 1,4,8)"
        config(["--compile", "--compile-batch-sizes", "four"])


def test_server_warm_up_compiles_into_the_directory_and_logs_its_lookups(monkeypatch, tmp_path):
    """The server points the compiles at --compile-cache-dir before its warm-up compiles anything, and the
    `compile_warmup` event says where the artifacts went and what the warm-up found there."""
    from torch._dynamo.utils import counters

    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.compile import CompiledStep
    from xstreamvggt.weights import ModelSource
    from xstreamvggt_server.config import ServerConfig
    from xstreamvggt_server.main import XsvServer

    monkeypatch.setenv(ENV, str(tmp_path / "before"))  # restored after the test
    seen_dir, events = [], []

    def warm_up(self, cache, shapes, frames=None):  # compiling stubbed out: minutes on a CPU
        seen_dir.append(os.environ[ENV])
        counters["aot_autograd"]["autograd_cache_hit"] += 3
        return []

    monkeypatch.setattr(CompiledStep, "warm_up", warm_up)
    monkeypatch.setattr("xstreamvggt_server.main.event", lambda name, **f: events.append((name, f)))
    kept = tmp_path / "kept"
    cfg = ServerConfig(model=ModelSource(random_preset="tiny"), device="cpu", metrics_port=None, compile=True,
                       compile_cache_dir=kept, default_target_size=56,
                       default_cache=CacheConfig(max_tokens=64)).validate()
    try:
        XsvServer(cfg, model=ModelSource(random_preset="tiny").load("cpu")).warm_up_compiled()
    finally:
        counters["aot_autograd"]["autograd_cache_hit"] -= 3
    assert seen_dir == [str(kept)] and kept.is_dir()
    warmups = [fields for name, fields in events if name == "compile_warmup"]
    assert len(warmups) == 1
    assert warmups[0]["compile_cache"] == {"dir": str(kept), "fx_graph_hits": 0, "fx_graph_misses": 0,
                                       "autograd_hits": 3, "autograd_misses": 0}

    # a directory the start-up check passed but mkdir refuses (root where a file system takes no new
    # directories): the start fails naming the flag, before anything compiles
    (tmp_path / "file").write_text("x")
    late = ServerConfig(model=ModelSource(random_preset="tiny"), device="cpu", metrics_port=None, compile=True,
                        compile_cache_dir=tmp_path / "file" / "sub", default_target_size=56,
                        default_cache=CacheConfig(max_tokens=64))
    for owner in ("xstreamvggt.compile_cache", "xstreamvggt_server.config"):
        monkeypatch.setattr(f"{owner}.check_cache_dir", lambda path: None)
    server = XsvServer(late.validate(), model=ModelSource(random_preset="tiny").load("cpu"))
    with pytest.raises(ValueError, match=r"^--compile-cache-dir: compile cache directory .*sub cannot be created: "
                                         r"Not a directory"):
        server.warm_up_compiled()
    assert seen_dir == [str(kept)] and [name for name, _ in events].count("compile_warmup") == 1
