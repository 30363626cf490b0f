"""gRPC server reflection as both `grpc.reflection.v1` (what current grpcurl, Postman and gRPC UI ask
first) and `grpc.reflection.v1alpha` (older tools).

grpcio-reflection (1.85) ships only the v1alpha service. The v1 protocol is the same messages under
another package, so one servicer answers both: the v1 method is registered with v1alpha's message
classes (the bytes on the wire are identical), and a v1 copy of reflection.proto is added to the
descriptor pool so that the v1 service can itself be described.
"""

from __future__ import annotations

from collections.abc import Sequence

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool
from grpc_reflection.v1alpha import reflection, reflection_pb2, reflection_pb2_grpc

V1ALPHA_SERVICE_NAME = reflection.SERVICE_NAME  # grpc.reflection.v1alpha.ServerReflection
V1_PACKAGE = "grpc.reflection.v1"
V1_SERVICE_NAME = f"{V1_PACKAGE}.ServerReflection"
_V1_FILE = "grpc/reflection/v1/reflection.proto"


def _add_v1_descriptor(pool: descriptor_pool.DescriptorPool) -> None:
    """Put a v1 copy of the v1alpha reflection.proto into `pool` (once)."""
    try:
        pool.FindFileByName(_V1_FILE)
        return
    except KeyError:
        pass
    fdp = descriptor_pb2.FileDescriptorProto()
    reflection_pb2.DESCRIPTOR.CopyToProto(fdp)
    old = fdp.package
    fdp.name, fdp.package = _V1_FILE, V1_PACKAGE
    fdp.options.Clear()  # language options name the v1alpha package
    for message in fdp.message_type:
        for f in message.field:
            if f.type_name.startswith(f".{old}."):
                f.type_name = f".{V1_PACKAGE}." + f.type_name[len(old) + 2:]
    for service in fdp.service:
        for m in service.method:
            m.input_type = m.input_type.replace(f".{old}.", f".{V1_PACKAGE}.")
            m.output_type = m.output_type.replace(f".{old}.", f".{V1_PACKAGE}.")
    pool.Add(fdp)


def enable_reflection(service_names: Sequence[str], server: grpc.Server) -> tuple[str, ...]:
    """Serve reflection v1 and v1alpha on `server` for `service_names` (plus both reflection services);
    returns the names listed."""
    _add_v1_descriptor(descriptor_pool.Default())
    names = (*service_names, V1_SERVICE_NAME, V1ALPHA_SERVICE_NAME)
    servicer = reflection.ReflectionServicer(names)
    reflection_pb2_grpc.add_ServerReflectionServicer_to_server(servicer, server)
    v1 = grpc.method_handlers_generic_handler(V1_SERVICE_NAME, {
        "ServerReflectionInfo": grpc.stream_stream_rpc_method_handler(
            servicer.ServerReflectionInfo,
            request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
            response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString),
    })
    server.add_generic_rpc_handlers((v1,))
    return names
