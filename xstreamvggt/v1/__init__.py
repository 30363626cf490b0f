"""The `xstreamvggt.v1` protocol modules under their library path: the same module objects as
`xstreamvggt_client.v1.*`, where they live so that the torch-free client distribution ships them
(one copy; see docs/client.md, "Packaging")."""

import sys

from xstreamvggt_client.v1 import reconstruction_pb2, reconstruction_pb2_grpc, status_details

__all__ = ["reconstruction_pb2", "reconstruction_pb2_grpc", "status_details"]

# `import xstreamvggt.v1.reconstruction_pb2` finds the module already loaded (never a second
# registration of the descriptors).
for _module in (reconstruction_pb2, reconstruction_pb2_grpc, status_details):
    sys.modules[f"{__name__}.{_module.__name__.rsplit('.', 1)[1]}"] = _module
