"""The wire vocabulary both sides import (`xstreamvggt.wire`): torch-free, one table per enum,
cache settings converted by name."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from xstreamvggt import wire
from xstreamvggt.cache.config import POLICIES, CacheConfig
from xstreamvggt.v1 import reconstruction_pb2 as pb


def test_the_wire_module_and_the_client_sdk_load_no_torch():
    code = ("import sys, xstreamvggt.wire, xstreamvggt_client, xstreamvggt_client.sync_client, "
            "xstreamvggt_client.core, xstreamvggt_client.wire; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "False"


def test_enum_names_come_from_the_proto_and_match_the_library():
    assert wire.POLICIES.names == POLICIES
    assert wire.RESIZE_MODES.names == ("crop", "pad", "none")
    assert wire.BACKPRESSURE.names == ("wait", "drop_oldest")
    assert wire.PRECISIONS.names == ("float32", "float16")
    assert wire.OUTPUTS.names == ("depth", "depth_conf", "world_points", "world_points_conf", "camera")
    assert wire.END_REASONS.names == ("client_end", "idle_timeout", "cancelled", "error", "drain")
    assert wire.DROP_REASONS.names == ("queue_full", "draining", "result_lost")
    assert wire.POLICIES.value("sliding") == pb.CACHE_POLICY_SLIDING and wire.POLICIES.value(None) == 0
    assert wire.END_REASONS.label(pb.END_REASON_DRAIN) == "drain" and wire.END_REASONS.label(0) == "unspecified"
    assert wire.RESIZE_MODES.name(0, default="pad") == "pad"
    with pytest.raises(ValueError, match="choose one of full, xstream, sliding, random"):
        wire.POLICIES.value("lru")
    with pytest.raises(ValueError, match="unknown precision value 9"):
        wire.PRECISIONS.name(9)
    assert wire.POLICIES.known(0) and not wire.POLICIES.known(99)


def test_server_metric_labels_are_the_wire_names():
    from xstreamvggt_server import metrics

    assert metrics.END_REASONS == wire.END_REASONS.names


def test_cache_settings_are_one_list_of_fields_on_every_side():
    config_fields = {f.name for f in dataclasses.fields(CacheConfig)}
    proto_fields = set(pb.CacheSettings.DESCRIPTOR.fields_by_name)
    request_fields = {f.name for f in dataclasses.fields(wire.CacheRequest)}
    assert set(wire.CACHE_FIELDS) == (config_fields & proto_fields) - {"policy"}
    # every setting a client can send is a CacheConfig setting (plus the frame count), and back
    assert request_fields == set(wire.CACHE_FIELDS) | {"policy", "max_frames"}
    assert proto_fields == request_fields


def test_cache_settings_round_trip_and_unset_fields_take_the_defaults():
    cfg = CacheConfig(policy="sliding", max_tokens=512, pool_size=8, kv_bits=8, group_size=32, quantize_camera=True)
    msg = wire.cache_settings_message(cfg, max_frames=7)
    assert (msg.policy, msg.max_tokens, msg.kv_bits, msg.max_frames) == (pb.CACHE_POLICY_SLIDING, 512, 8, 7)
    defaults = CacheConfig(seed=3)
    assert wire.cache_config_from_proto(msg, defaults) == dataclasses.replace(cfg, seed=3)
    assert wire.cache_config_from_proto(pb.CacheSettings(), defaults) == defaults
    partial = wire.cache_config_from_proto(pb.CacheSettings(max_tokens=100), defaults)
    assert partial == dataclasses.replace(defaults, max_tokens=100)
    # the client's request says the same as the config it names
    assert wire.cache_request_from_config(cfg, 7).to_proto() == msg
    assert wire.CacheRequest().to_proto() == pb.CacheSettings()
    with pytest.raises(ValueError, match="kv_bits must be one of"):
        wire.cache_config_from_proto(pb.CacheSettings(kv_bits=5), defaults)
    with pytest.raises(ValueError, match="max_frames must be >= 0"):
        wire.CacheRequest(max_frames=-1).to_proto()


def test_tensor_codec_round_trips_and_refuses_bad_tensors():
    x = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    for dt in (pb.DTYPE_FLOAT32, pb.DTYPE_FLOAT16, pb.DTYPE_FLOAT64):
        np.testing.assert_array_equal(wire.decode_tensor(wire.encode_tensor(x, dt)), x)
    t = pb.Tensor()
    wire.fill_tensor(t, x, pb.DTYPE_FLOAT16)
    assert list(t.shape) == [2, 3, 4] and t.dtype == pb.DTYPE_FLOAT16 and len(t.data) == 48
    assert wire.decode_optional_tensor(pb.Tensor()) is None
    with pytest.raises(ValueError, match="needs"):
        wire.decode_tensor(pb.Tensor(data=b"\0" * 5, shape=[2], dtype=pb.DTYPE_FLOAT32))
    with pytest.raises(ValueError, match="unknown tensor dtype"):
        wire.decode_tensor(pb.Tensor(data=b"", shape=[0], dtype=99))


def test_the_patch_size_of_the_torch_free_size_rule_is_the_model_one():
    from xstreamvggt.config import ModelConfig
    from xstreamvggt.images import PATCH_SIZE

    assert PATCH_SIZE == ModelConfig().patch_size


def test_the_library_paths_are_the_client_modules():
    """The protocol modules live in the client package; the library's paths are the same objects."""
    import xstreamvggt.images
    import xstreamvggt.v1.reconstruction_pb2
    import xstreamvggt_client.images
    import xstreamvggt_client.v1.reconstruction_pb2
    import xstreamvggt_client.v1.wire

    assert xstreamvggt.v1.reconstruction_pb2 is xstreamvggt_client.v1.reconstruction_pb2 is pb
    assert wire is xstreamvggt_client.v1.wire and xstreamvggt.images is xstreamvggt_client.images
