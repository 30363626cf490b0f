"""Install hints for optional extras name the distribution that is running (`xstreamvggt_client.extras`)."""

from __future__ import annotations

import re
import tomllib

import pytest

from xstreamvggt_client import extras

from conftest import REPO


def test_the_client_extras_table_matches_client_pyproject():
    declared = tomllib.loads((REPO / "client" / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    declared.pop("all")
    assert {k: tuple(v) for k, v in declared.items()} == extras.CLIENT_EXTRAS


def test_hints_for_the_main_distribution_use_its_extras_or_the_bare_requirements(monkeypatch):
    main = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    monkeypatch.setattr(extras, "main_extras", lambda: frozenset(main))
    assert extras.install_hint("rerun", extras.MAIN) == "pip install 'xstreamvggt[rerun]'"
    assert extras.install_hint("plot", extras.MAIN) == "pip install 'xstreamvggt[plot]'"
    assert "opencv" not in main  # the main distribution has no such extra: its packages, not ./client
    assert extras.install_hint("opencv", extras.MAIN) == "pip install 'opencv-python-headless>=4.8'"


def test_hints_for_the_client_distribution_install_from_the_checkout():
    assert extras.install_hint("rerun", extras.CLIENT) == "pip install './client[rerun]'"
    assert extras.install_hint("opencv", extras.CLIENT) == "pip install './client[opencv]'"
    with pytest.raises(ValueError):
        extras.install_hint("nope")


def test_this_environment_runs_the_main_distribution():
    assert extras.running_distribution() == extras.MAIN  # `pip install -e .`: the main one bundles the client


def test_no_message_hard_codes_an_install_command():
    """Every hint comes from install_hint: no 'xstreamvggt-client[...]' (not on PyPI) or bare opencv-python."""
    bad = re.compile(r"pip install [^\n]*(xstreamvggt-client\[|opencv-python(?!-headless))")
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "client").rglob("*.py")
                 if "build" not in p.parts and p.name != "extras.py" and bad.search(p.read_text())]
    assert offenders == []


def test_sink_and_source_messages_carry_the_hint(monkeypatch):
    import builtins

    from xstreamvggt_client import sources
    from xstreamvggt_client.sinks.rerun_sink import RerunSink

    real_import = builtins.__import__

    def no_rerun(name, *a, **kw):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(name)
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    with pytest.raises(RuntimeError, match=re.escape(extras.install_hint("rerun"))):
        RerunSink(path="x.rrd")
    monkeypatch.setattr(builtins, "__import__", real_import)
    monkeypatch.setattr(sources, "_cv2", lambda: None)
    with pytest.raises(sources.SourceError) as info:
        sources.WebcamSource(0)
    assert str(info.value) == f"a webcam source needs OpenCV: {extras.install_hint('opencv')}"
    assert "xstreamvggt[" in str(info.value) or "opencv-python-headless" in str(info.value)
