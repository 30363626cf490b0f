"""`xstreamvggt eval efficiency` on the tiny model: numbers, emulated OOM, table and plot."""

from __future__ import annotations

import json
import warnings

import pytest

from xstreamvggt.cli import main
from xstreamvggt.eval.efficiency import parse_configs

from conftest import TINY


def test_parse_configs():
    full, x, y = parse_configs("full, xstream:96:4 ,sliding:40:16")
    assert (full.policy, full.kv_bits) == ("full", 16)
    assert (x.policy, x.max_tokens, x.kv_bits) == ("xstream", 96, 4)
    assert (y.policy, y.max_tokens, y.kv_bits) == ("sliding", 40, 16)
    with pytest.raises(ValueError):
        parse_configs("bogus")


@pytest.mark.parametrize("entry", ["xstream:lots", "xstream:2048:4:9", "xstream:2048:3", "bogus"])
def test_bad_config_entry_is_named_in_one_line(entry, tmp_path, capsys):
    rc = main(["eval", "efficiency", "--random-model", "tiny", "--configs", f"full,{entry}", "--lengths", "2",
               "--size", "56", "--out", str(tmp_path / "eff"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and f"cache configuration '{entry}':" in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_efficiency_cli_measures_bounded_vs_full_and_marks_oom(tmp_path, tiny_dir, capsys, monkeypatch):
    out = tmp_path / "eff"
    rc = main(["eval", "efficiency", "--model-config", str(TINY / "config.json"), "--weights",
               str(TINY / "weights.safetensors"), "--configs", "full,xstream:40:4", "--lengths", "2,4,8",
               "--size", "56", "--out", str(out), "--no-progress"])
    assert rc == 0
    report = json.loads((out / "efficiency.json").read_text())
    full, bounded = report["runs"]
    tpf = report["tokens_per_frame"]
    assert tpf == 17  # 3x4 patches + camera + 4 registers at 42x56
    assert [p["frames"] for p in full["points"]] == [2, 4, 8]
    # the full cache grows linearly with frames (its capacity x1.5 geometrically, so within 1.5x of
    # linear); the bounded one (40 tokens per layer) grows far less
    f = {p["frames"]: p["cache_bytes"] for p in full["points"]}
    assert 4 * f[2] <= f[8] <= 1.5 * 4 * f[2] and f[2] > 0
    b = {p["frames"]: p["cache_bytes"] for p in bounded["points"]}
    assert b[8] < f[8] and b[8] - b[4] < (f[8] - f[4]) / 2
    for r in report["runs"]:
        for p in r["points"]:
            assert p["fps"] > 0 and p["peak_mem_bytes"] > 0
            if p["budget_bytes"] is not None:  # the budget is an upper bound of what the cache holds
                assert p["cache_bytes"] <= p["budget_bytes"]
    assert (out / "efficiency.png").stat().st_size > 10_000
    assert "| StreamVGGT (full cache) | 8 |" in (out / "efficiency.md").read_text()

    # a limit below the process's own footprint: every configuration stops at frame 1 as OOM
    import matplotlib.pyplot as plt

    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figures.append(fig), close(fig)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main(["eval", "efficiency", "--model-config", str(TINY / "config.json"), "--configs", "full",
                   "--lengths", "2,4", "--size", "56", "--memory-limit-gb", "0.01", "--out", str(out),
                   "--no-progress"])
    assert rc == 0
    # the plot says why it is empty, and draws no empty legends (matplotlib warns of those)
    assert not [w for w in caught if "No artists with labels" in str(w.message)], [str(w.message) for w in caught]
    texts = [t.get_text() for t in figures[-1].axes[0].texts]
    assert texts == ["StreamVGGT (full cache): OOM at frame 1, nothing measured"], texts
    report = json.loads((out / "efficiency.json").read_text())
    assert report["runs"][0]["oom_at"] == 1 and report["runs"][0]["points"] == []
    assert "**OOM**" in capsys.readouterr().out


@pytest.mark.parametrize("flag,value", [("--height", "-14"), ("--memory-limit-gb", "0"), ("--memory-limit-gb", "-1")])
def test_non_positive_sizes_and_limits_are_refused(flag, value, tmp_path, capsys):
    rc = main(["eval", "efficiency", "--random-model", "tiny", "--lengths", "2", "--size", "56",
               flag, value, "--out", str(tmp_path / "eff"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{flag} must be positive, got" in err and "Traceback" not in err, err
    assert not (tmp_path / "eff").exists()


def test_no_model_flag_is_refused_before_building_a_random_1b_model(tmp_path, capsys):
    rc = main(["eval", "efficiency", "--lengths", "2", "--out", str(tmp_path / "eff"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "no model" in err and "--random-weights" in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "eff").exists()
    rc = main(["eval", "efficiency", "--random-model", "tiny", "--random-weights", "--lengths", "2",
               "--out", str(tmp_path / "eff"), "--no-progress"])
    assert rc == 2 and "--random-weights is for runs without a model flag" in capsys.readouterr().err


def test_efficiency_says_what_model_it_builds(tmp_path, capsys):
    rc = main(["eval", "efficiency", "--random-model", "tiny", "--configs", "full", "--lengths", "1",
               "--size", "56", "--out", str(tmp_path / "eff"), "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "eval efficiency: timing tiny: building tiny (random weights, seed 0) on auto" in err
    assert " M parameters on cpu in " in err


@pytest.mark.parametrize("lengths,bad", [("abc", "'abc'"), ("10,x", "'x'"), ("0,5", "'0'"), (",", "none")])
def test_bad_lengths_name_the_flag(lengths, bad, tmp_path, capsys):
    rc = main(["eval", "efficiency", "--random-model", "tiny", "--configs", "full", "--lengths", lengths,
               "--size", "56", "--out", str(tmp_path / "eff"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--lengths must be comma-separated positive frame counts" in err and bad in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_summary_says_higher_and_larger_when_the_bounded_cache_costs_more():
    from xstreamvggt.eval.efficiency import summary_ratios

    def run(label, peak, cache):
        return {"label": label, "points": [{"frames": 8, "fps": 2.0, "peak_mem_bytes": peak, "cache_bytes": cache}]}

    report = {"runs": [run("full", 990, 980), run("xstream", 1000, 1000), run("small", 500, 245),
                       run("same", 991, 980)]}
    bigger, smaller, same = summary_ratios(report)
    assert "peak memory 1.01x higher, cache 1.02x larger" in bigger, bigger
    assert "peak memory 1.98x lower, cache 4.00x smaller" in smaller, smaller
    assert "peak memory about the same, cache about the same" in same, same
