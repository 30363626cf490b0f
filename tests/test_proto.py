"""The committed stubs match the .proto files, and the protocol keeps its conventions."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROTO = REPO / "proto" / "xstreamvggt" / "v1" / "reconstruction.proto"


def _load_gen_proto():
    spec = importlib.util.spec_from_file_location("gen_proto", REPO / "scripts" / "gen_proto.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["gen_proto"] = module
    spec.loader.exec_module(module)
    return module


def test_committed_stubs_match_regeneration(tmp_path):
    gen = _load_gen_proto()
    generated = gen.generate(tmp_path)
    assert len(generated) == 3 * len(gen.proto_files())
    for path in generated:
        committed = REPO / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} is not committed; run scripts/gen_proto.py"
        assert committed.read_bytes() == path.read_bytes(), (
            f"{committed.relative_to(REPO)} differs from a fresh generation: run "
            "`python scripts/gen_proto.py` (with the grpcio-tools version pinned in the dev extra)")


def test_package_is_versioned_and_importable():
    from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc

    assert pb.DESCRIPTOR.package == "xstreamvggt.v1"
    service = pb.DESCRIPTOR.services_by_name["Reconstruction"]
    stream = service.methods_by_name["Stream"]
    assert stream.client_streaming and stream.server_streaming
    assert not service.methods_by_name["GetServerInfo"].client_streaming
    assert hasattr(pb_grpc, "ReconstructionStub") and hasattr(pb_grpc, "add_ReconstructionServicer_to_server")


def test_every_enum_has_unspecified_zero():
    from xstreamvggt.v1 import reconstruction_pb2 as pb

    assert pb.DESCRIPTOR.enum_types_by_name, "no enums found"
    for enum in pb.DESCRIPTOR.enum_types_by_name.values():
        zero = enum.values_by_number[0].name
        assert zero.endswith("_UNSPECIFIED"), f"{enum.name}: zero value is {zero}"
        # every value carries the enum's prefix (proto style guide), e.g. DTYPE_FLOAT32
        prefix = zero[: -len("UNSPECIFIED")]
        assert all(v.name.startswith(prefix) for v in enum.values), enum.name


def test_every_field_and_enum_value_is_documented():
    """Each field / enum value line is directly preceded by a `//` comment line."""
    lines = PROTO.read_text().splitlines()
    decl = re.compile(r"^\s*(?:repeated\s+|map<[^>]+>\s+)?[\w.]+\s+\w+\s*=\s*\d+;|^\s*[A-Z][A-Z0-9_]*\s*=\s*\d+;")
    undocumented = [
        line.strip() for i, line in enumerate(lines)
        if decl.match(line) and not lines[i - 1].strip().startswith("//")
    ]
    assert not undocumented, f"undocumented declarations: {undocumented}"


def test_large_result_round_trips():
    """A 518x518 float32 result (more than gRPC's 4 MB default) serializes and parses intact."""
    import numpy as np

    from xstreamvggt.v1 import reconstruction_pb2 as pb

    pts = np.random.default_rng(0).standard_normal((518, 518, 3)).astype("<f4")
    msg = pb.ServerMessage(result=pb.FrameResult(
        sequence_number=7,
        world_points=pb.Tensor(data=pts.tobytes(), shape=pts.shape, dtype=pb.DTYPE_FLOAT32)))
    data = msg.SerializeToString()
    assert len(data) > 3 * 2**20
    back = pb.ServerMessage.FromString(data)
    arr = np.frombuffer(back.result.world_points.data, "<f4").reshape(tuple(back.result.world_points.shape))
    np.testing.assert_array_equal(arr, pts)


@pytest.mark.parametrize("field", ["open", "frame", "close"])
def test_client_message_oneof(field):
    from xstreamvggt.v1 import reconstruction_pb2 as pb

    msg = pb.ClientMessage(**{field: {}})
    assert msg.WhichOneof("kind") == field
