"""The shared flags (xstreamvggt/cli/options.py): one name and one meaning in every subcommand."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from xstreamvggt.cache.config import KV_BITS, POLICIES, CacheConfig
from xstreamvggt.cli import (
    bench_client,
    budget,
    build_parser,
    eval as eval_cli,
    main,
    options,
    reconstruct,
    serve,
    stream,
)
from xstreamvggt.weights import ModelSource
from xstreamvggt.wire import CacheRequest

from conftest import EXAMPLE_BUILDING, TINY

# argv prefix of each subcommand that has the cache flags, and the defaults its run() applies
CACHE_COMMANDS = {
    "reconstruct": (["reconstruct", "in.npz", "--out", "o.npz"], reconstruct.CACHE_DEFAULTS),
    "serve": (["serve"], serve.CACHE_DEFAULTS),
    "stream": (["stream", "src", "--out", "d"], None),
    "bench-client": (["bench-client"], None),
    "eval": (["eval", "depth", "--dataset", "sintel", "--root", "r", "--out", "o"], eval_cli.CACHE_DEFAULTS),
    "budget": (["budget"], budget.CACHE_DEFAULTS),
}
MODEL_COMMANDS = {
    "reconstruct": ["reconstruct", "in.npz", "--out", "o.npz"],
    "serve": ["serve"],
    "eval": ["eval", "pose", "--dataset", "tum", "--root", "r", "--out", "o"],
    "eval efficiency": ["eval", "efficiency", "--out", "o"],
}
CACHE_FLAGS = ["--cache", "sliding", "--cache-tokens", "512", "--pool-size", "8", "--kv-bits", "8",
               "--group-size", "32", "--quantize-camera"]


@pytest.fixture(autouse=True)
def _no_server_env(monkeypatch):
    """serve reads XSV_* defaults: keep the caller's environment out of these parses."""
    import os

    for key in [k for k in os.environ if k.startswith("XSV_")]:
        monkeypatch.delenv(key)


def parse(argv):
    return build_parser().parse_args(argv)


def cache_of(name, *flags):
    prefix, defaults = CACHE_COMMANDS[name]
    return options.cache_config_from_args(parse([*prefix, *flags]), defaults)


def test_the_choice_lists_are_the_library_ones():
    from xstreamvggt_server.config import DTYPES

    assert options.POLICIES == POLICIES and options.KV_BITS == KV_BITS
    assert set(options.DTYPES) == set(DTYPES)


@pytest.mark.parametrize("name", list(CACHE_COMMANDS))
def test_same_cache_flags_same_cache_config(name):
    want = CacheConfig(policy="sliding", max_tokens=512, pool_size=8, kv_bits=8, group_size=32, quantize_camera=True)
    got = cache_of(name, *CACHE_FLAGS)
    assert got == want and type(got) is CacheConfig


@pytest.mark.parametrize("name", ["stream", "bench-client"])
def test_clients_send_what_was_given_and_leave_the_rest_to_the_server(name):
    prefix, _ = CACHE_COMMANDS[name]
    cfg = stream.session_config(parse([*prefix, *CACHE_FLAGS]), "folder", 10, (28, 28))
    c = cfg.cache
    assert (c.policy, c.max_tokens, c.pool_size, c.kv_bits, c.group_size, c.quantize_camera) == \
        ("sliding", 512, 8, 8, 32, True)
    cfg = stream.session_config(parse(prefix), "folder", 10, (28, 28))
    assert cfg.cache == CacheRequest()  # nothing given: every field left to the server
    m = cfg.to_proto().cache
    assert (m.policy, m.max_tokens, m.pool_size, m.kv_bits, m.group_size, m.quantize_camera) == \
        (0, 0, 0, 0, 0, False)  # 0 / UNSPECIFIED: the server's default
    # no --size / --resize: 0 / None, the server's --size and --resize (stream reads them with GetServerInfo)
    assert cfg.target_size == 0 and cfg.resize is None
    m = cfg.to_proto()
    assert (m.target_size, m.resize_mode) == (0, 0)
    cfg = stream.session_config(parse([*prefix, "--size", "112", "--resize", "pad"]), "folder", 10, (28, 28))
    assert cfg.target_size == 112 and cfg.resize == "pad"


@pytest.mark.parametrize("name", list(CACHE_COMMANDS))
def test_kv_bits_default_rule(name):
    assert cache_of(name, "--cache", "full").kv_bits == 16
    for policy in ("xstream", "sliding", "random"):
        assert cache_of(name, "--cache", policy).kv_bits == 4
    assert cache_of(name, "--cache", "full", "--kv-bits", "8").kv_bits == 8
    assert cache_of(name, "--cache", "xstream", "--kv-bits", "16").kv_bits == 16


def test_each_command_keeps_its_own_cache_defaults():
    assert cache_of("reconstruct") == CacheConfig(policy="full", kv_bits=16)  # StreamVGGT parity
    for name in ("serve", "eval", "budget"):
        assert cache_of(name) == CacheConfig(policy="xstream", max_tokens=2048, pool_size=16, kv_bits=4,
                                             group_size=64, quantize_camera=False), name
    for name in ("stream", "bench-client"):  # nothing given: nothing sent
        assert options.cache_settings_from_args(parse(CACHE_COMMANDS[name][0])) == {}
    cfg = stream.session_config(parse([*CACHE_COMMANDS["stream"][0], "--cache", "full"]), "folder", 5, (28, 28))
    assert (cfg.cache.policy, cfg.cache.kv_bits, cfg.cache.max_frames) == ("full", 16, 5)


def test_serve_environment_follows_the_new_names(monkeypatch):
    monkeypatch.setenv("XSV_CACHE", "full")
    monkeypatch.setenv("XSV_CACHE_TOKENS", "777")
    monkeypatch.setenv("XSV_SIZE", "224")
    monkeypatch.setenv("XSV_RESIZE", "pad")
    args = parse(["serve", "--random-model", "tiny"])
    cfg = serve.config_from_args(args)
    assert cfg.default_cache.policy == "full" and cfg.default_cache.kv_bits == 16
    assert cfg.default_cache.max_tokens == 777
    assert cfg.default_target_size == 224 and cfg.default_resize_mode == "pad"
    monkeypatch.setenv("XSV_KV_BITS", "8")
    assert serve.config_from_args(parse(["serve", "--random-model", "tiny"])).default_cache.kv_bits == 8


@pytest.mark.parametrize("flags,want", [
    (["--checkpoint", "lch01/StreamVGGT"], ModelSource(checkpoint="lch01/StreamVGGT")),
    (["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors")],
     ModelSource(model_config=str(TINY / "config.json"), weights=TINY / "weights.safetensors")),
    (["--random-model", "tiny", "--seed", "3"], ModelSource(random_preset="tiny", seed=3)),
])
def test_same_model_flags_same_model_source(flags, want):
    for name, prefix in MODEL_COMMANDS.items():
        args = parse([*prefix, *flags, "--device", "cpu", "--dtype", "float32"])
        assert options.model_source_from_args(args) == want, name
        assert (args.device, args.dtype) == ("cpu", "float32"), name
    cfg = serve.config_from_args(parse(["serve", *flags]))
    assert cfg.model == want


def test_seed_without_random_model_is_refused_not_ignored():
    for name, prefix in MODEL_COMMANDS.items():
        args = parse([*prefix, "--checkpoint", "lch01/StreamVGGT", "--seed", "3"])
        with pytest.raises(options.CLIError, match="--seed sets the weights of --random-model"):
            options.model_source_from_args(args)
    assert options.model_source_from_args(parse([*MODEL_COMMANDS["reconstruct"], "--random-model", "tiny"])) == \
        ModelSource(random_preset="tiny", seed=0)  # no --seed: seed 0, as before


def test_model_source_loads_a_seeded_random_model():
    a = ModelSource(random_preset="tiny", seed=1).load("cpu")
    b = ModelSource(random_preset="tiny", seed=1).load("cpu")
    c = ModelSource(random_preset=str(TINY / "config.json"), seed=2).load("cpu")
    assert not a.training
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa if sa[k].is_floating_point())
    assert ModelSource(random_preset="tiny").untrained and not ModelSource(checkpoint="x").untrained


@pytest.mark.parametrize("source,message", [
    (ModelSource(), "no model"),
    (ModelSource(checkpoint="x", random_preset="tiny"), "more than one model (--checkpoint and --random-model)"),
    (ModelSource(weights=Path("w.safetensors")), "--weights needs --model-config"),
    (ModelSource(model_config="tiny"), "--model-config needs --weights"),
    (ModelSource(model_config="/no/config.json", weights=TINY / "weights.safetensors"), "file not found"),
])
def test_model_source_names_the_problem(source, message):
    with pytest.raises(ValueError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        source.validate()


def test_resolve_device():
    assert options.resolve_device("cpu") == torch.device("cpu")
    assert options.resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(options.CLIError, match="bad --device 'gpu0'"):
        options.resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(options.CLIError, match="CUDA is not available"):
            options.resolve_device("cuda:0")


def _bad_value_cases(tmp_path):
    out = str(tmp_path / "o")
    return {
        "reconstruct": ["reconstruct", str(TINY / "inputs.npz"), "--random-model", "tiny", "--out", out + ".npz"],
        "serve": ["serve", "--random-model", "tiny", "--port", "0", "--metrics-port", "off"],
        "stream": ["stream", str(EXAMPLE_BUILDING), "--out", out, "--server", "127.0.0.1:1"],
        "bench-client": ["bench-client", "--frames", "1", "--server", "127.0.0.1:1"],
        "eval": ["eval", "depth", "--dataset", "sintel", "--root", str(tmp_path), "--out", out, "--random-model",
                 "tiny"],
        "eval efficiency": ["eval", "efficiency", "--out", out, "--random-model", "tiny"],
        "budget": ["budget"],
    }


@pytest.mark.parametrize("flags,message", [
    (["--kv-bits", "3"], "--kv-bits: kv_bits must be one of (2, 4, 8, 16), got 3"),
    (["--cache-tokens", "0"], "--cache-tokens: max_tokens must be >= 1, got 0"),
    (["--group-size", "1", "--kv-bits", "4"], "--group-size: group_size must be >= 2 for 4-bit storage"),
    (["--pool-size", "0"], "--pool-size: pool_size must be >= 1, got 0"),
    (["--size", "100"], "--size must be a positive multiple of 14 up to 1036, got 100"),
    (["--size", "100002"], "--size must be a positive multiple of 14 up to 1036, got 100002"),
])
def test_a_bad_value_is_one_clear_line_in_every_command(flags, message, tmp_path, capsys):
    for name, argv in _bad_value_cases(tmp_path).items():
        command = parse(argv)
        if not all(hasattr(command, f.lstrip("-").replace("-", "_")) for f in flags[::2]):
            continue  # e.g. budget has no --size, eval efficiency no cache flags
        rc = main([*argv, *flags])
        err = capsys.readouterr().err
        assert rc == 2, (name, err)
        assert message in err and "Traceback" not in err and err.count("\n") == 1, (name, err)
        assert err.startswith(f"xstreamvggt {argv[0]}: error: "), err


def test_a_torch_below_the_floor_is_one_clear_line_in_every_command_that_runs_the_model(tmp_path, monkeypatch,
                                                                                         capsys):
    monkeypatch.setattr(torch, "__version__", "2.4.1+cu121")
    cases = _bad_value_cases(tmp_path)
    for name in ("reconstruct", "serve", "eval", "eval efficiency"):  # the client commands and budget need none
        rc = main(cases[name])
        err = capsys.readouterr().err
        assert rc == 2, (name, err)
        assert "needs torch >= 2.8, but this is torch 2.4.1+cu121" in err, (name, err)
        assert "Traceback" not in err and err.count("\n") == 1, (name, err)
        assert err.startswith(f"xstreamvggt {cases[name][0]}: error: "), err


@pytest.mark.parametrize("old", [["reconstruct", "x", "--out", "o", "--resolution", "154"],
                                 ["reconstruct", "x", "--out", "o", "--random-tiny"],
                                 ["serve", "--cache-policy", "full"], ["serve", "--max-tokens", "9"],
                                 ["serve", "--target-size", "224"], ["serve", "--resize-mode", "pad"],
                                 ["eval", "efficiency", "--out", "o", "--image-size", "56"],
                                 ["eval", "depth", "--dataset", "sintel", "--root", "r", "--out", "o",
                                  "--preprocess", "pad"],
                                 ["stream", "s", "--out", "o", "--cache", "bogus"]])
def test_old_names_and_bad_choices_are_refused(old, capsys):
    with pytest.raises(SystemExit) as e:
        parse(old)
    assert e.value.code == 2
    assert "error: " in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv,message", [
    (["serve", "--cache-policy", "full"], "--cache-policy was renamed --cache"),
    (["serve", "--port", "0", "--max-tokens=9"], "--max-tokens was renamed --cache-tokens"),
    (["reconstruct", "x", "--out", "o", "--random-tiny"], "--random-tiny was renamed --random-model tiny"),
    (["eval", "efficiency", "--out", "o", "--image-size", "56"], "--image-size was renamed --size"),
])
def test_an_old_flag_name_is_refused_naming_the_new_one(argv, message, capsys):
    assert main(argv) == 2
    assert capsys.readouterr().err == f"xstreamvggt {argv[0]}: error: {message}\n"


def test_an_old_serve_variable_is_refused_naming_the_new_one(monkeypatch, capsys):
    monkeypatch.setenv("XSV_CACHE_POLICY", "sliding")
    assert main(["serve", "--random-model", "tiny"]) == 2
    assert "XSV_CACHE_POLICY was renamed XSV_CACHE (as --cache-policy was renamed --cache)" in capsys.readouterr().err


def test_a_misspelt_serve_variable_is_named_and_others_tools_variables_are_not(monkeypatch):
    """XSV_MAX_SESION=3 in a manifest was ignored without a word; the client's and the benchmarks' XSV_*
    names are not serve's, and are left alone."""
    from xstreamvggt.cli import build_parser
    from xstreamvggt.cli.serve import misspelt_env_names

    args = build_parser().parse_args(["serve", "--random-model", "tiny"])
    environ = {"XSV_MAX_SESION": "3", "XSV_METRICS_PROT": "9101", "XSV_TOKEN": "t", "XSV_SERVER": "h:1",
               "XSV_BENCH_RESULTS": "/tmp", "XSV_MAX_SESSIONS": "4", "XSV_CACHE_POLICY": "full", "PATH": "/bin"}
    assert misspelt_env_names(args._env_names, environ) == {"XSV_MAX_SESION": "XSV_MAX_SESSIONS",
                                                            "XSV_METRICS_PROT": "XSV_METRICS_PORT"}
    assert {"XSV_MAX_SESSIONS", "XSV_PORT", "XSV_ALLOW_FULL", "XSV_AUTH_TOKEN_FILE"} <= args._env_names


def test_a_misspelt_serve_variable_is_a_warning_event_at_start(monkeypatch, capsys):
    import logging

    import xstreamvggt_server.main

    server_log = logging.getLogger("xstreamvggt.server")  # serve's JSON handler writes to capsys' stderr:
    monkeypatch.setattr(server_log, "handlers", [])       # restored after the test, before that is closed
    monkeypatch.setattr(server_log, "propagate", server_log.propagate)
    monkeypatch.setattr(server_log, "level", server_log.level)
    monkeypatch.setenv("XSV_MAX_SESION", "3")
    monkeypatch.setattr(xstreamvggt_server.main, "serve", lambda cfg: 0)  # the config and the warnings only
    assert main(["serve", "--random-model", "tiny", "--port", "0", "--metrics-port", "off"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().err.splitlines() if line.startswith("{")]
    unknown = [e for e in lines if e.get("event") == "environment_variable_unknown"]
    assert len(unknown) == 1 and unknown[0]["variable"] == "XSV_MAX_SESION"
    assert unknown[0]["did_you_mean"] == "XSV_MAX_SESSIONS" and unknown[0]["level"] == "warning"


def test_serve_help_shows_each_default_once(capsys):
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: ())" not in text and "(default: 1 and --max-batch-size)" in text


@pytest.mark.parametrize("command", [[], ["reconstruct"], ["serve"], ["stream"], ["bench-client"], ["eval"],
                                     ["eval", "depth"], ["eval", "efficiency"], ["budget"]])
def test_help_works(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([*command, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: xstreamvggt")
    if command and command not in (["eval"],):
        shared = {"--cache", "--kv-bits"} if command[-1] not in ("efficiency",) else {"--size", "--random-model"}
        assert shared <= set(text.replace(",", " ").split()), text


def test_building_the_parser_does_not_import_torch():
    code = "import sys; from xstreamvggt.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_bench_client_reuses_the_stream_session_flags():
    args = parse(["bench-client", *CACHE_FLAGS, "--size", "224", "--resize", "pad"])
    assert (args.size, args.resize) == (224, "pad")
    assert bench_client.add_session_args is stream.add_session_args


@pytest.mark.slow
def test_a_closed_stdout_is_not_a_traceback():
    # `xstreamvggt budget | head -0`: the reader is gone before the first line is written
    p = subprocess.Popen([sys.executable, "-m", "xstreamvggt", "budget"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait() == 141 and "Traceback" not in err and "BrokenPipe" not in err, err


@pytest.mark.parametrize("argv, flag", [
    (["serve", "--random-model", "tiny", "--auth-token-file", "/nonexistent/token"], "--auth-token-file"),
    (["stream", str(TINY / "inputs.npz"), "--out", "/tmp/xsv-unused", "--token-file", "/nonexistent/token"],
     "--token-file"),
])
def test_unreadable_token_file_is_one_line_naming_the_flag(argv, flag, capsys):
    from xstreamvggt.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot read {flag}" in err[0]


@pytest.mark.parametrize("contents", ["", "\n  \n"])
@pytest.mark.parametrize("command, flag", [(["serve", "--random-model", "tiny"], "--auth-token-file"),
                                           (["stream", str(TINY / "inputs.npz"), "--out", "/tmp/xsv-unused"],
                                            "--token-file")])
def test_empty_token_file_is_refused_not_taken_as_no_auth(command, flag, contents, tmp_path, capsys):
    from xstreamvggt.cli import main

    token = tmp_path / "token"
    token.write_text(contents)
    assert main([*command, flag, str(token)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{flag} {token} is empty" in err[0], err


def test_bad_tls_files_are_named_before_the_port_is_bound(tmp_path, capsys):
    """A key that is not the certificate's, a file that is not PEM, a CA bundle without a certificate: one
    line naming the flags (grpcio's own failure only says the port cannot be bound)."""
    from xstreamvggt.cli import main

    from conftest import make_test_certificates

    certs = make_test_certificates(tmp_path)
    junk = tmp_path / "junk.pem"
    junk.write_text("not PEM\n")
    base = ["serve", "--random-model", "tiny", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0"]
    cases = [
        (["--tls-cert", certs / "server.pem", "--tls-key", certs / "client.key"], "KEY_VALUES_MISMATCH"),
        (["--tls-cert", certs / "server.pem", "--tls-key", certs / "server.pem"], "--tls-key"),
        (["--tls-cert", junk, "--tls-key", certs / "server.key"], "--tls-cert"),
        (["--tls-cert", certs / "server.pem", "--tls-key", certs / "server.key", "--tls-client-ca", junk],
         "--tls-client-ca"),
    ]
    for flags, named in cases:
        assert main([*base, *map(str, flags)]) == 2, flags
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and named in err[0] and "cannot bind" not in err[0], err
