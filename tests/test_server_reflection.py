"""Server reflection answers as grpc.reflection.v1 and v1alpha: lists the services and describes them."""

from __future__ import annotations

import grpc
import pytest
from google.protobuf import descriptor_pb2
from grpc_reflection.v1alpha import reflection_pb2

from xstreamvggt_server.reflection import V1_SERVICE_NAME, V1ALPHA_SERVICE_NAME

from server_helpers import running_server


@pytest.fixture(scope="module")
def channel():
    with running_server() as server:
        ch = grpc.insecure_channel(f"127.0.0.1:{server.port}")
        yield ch
        ch.close()


def _ask(channel, service: str, request: reflection_pb2.ServerReflectionRequest):
    call = channel.stream_stream(f"/{service}/ServerReflectionInfo",
                                 request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                                 response_deserializer=reflection_pb2.ServerReflectionResponse.FromString)
    return next(call(iter([request]), timeout=10))


@pytest.mark.parametrize("service", [V1_SERVICE_NAME, V1ALPHA_SERVICE_NAME])
def test_both_reflection_versions_list_and_describe_the_services(channel, service):
    resp = _ask(channel, service, reflection_pb2.ServerReflectionRequest(list_services=""))
    names = {s.name for s in resp.list_services_response.service}
    assert {"xstreamvggt.v1.Reconstruction", "grpc.health.v1.Health", V1_SERVICE_NAME, V1ALPHA_SERVICE_NAME} <= names
    for symbol, package in (("xstreamvggt.v1.Reconstruction", "xstreamvggt.v1"),
                            (V1_SERVICE_NAME, "grpc.reflection.v1"), (V1ALPHA_SERVICE_NAME, "grpc.reflection.v1alpha")):
        resp = _ask(channel, service, reflection_pb2.ServerReflectionRequest(file_containing_symbol=symbol))
        assert resp.WhichOneof("message_response") == "file_descriptor_response", (symbol, resp)
        files = [descriptor_pb2.FileDescriptorProto.FromString(b)
                 for b in resp.file_descriptor_response.file_descriptor_proto]
        (own,) = [f for f in files if f.package == package]
        methods = {m.name: m for s in own.service for m in s.method}
        if package.startswith("grpc.reflection"):  # the v1 copy refers to its own messages
            assert methods["ServerReflectionInfo"].input_type == f".{package}.ServerReflectionRequest"
