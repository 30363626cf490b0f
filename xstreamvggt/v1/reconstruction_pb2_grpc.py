"""Re-export of `xstreamvggt_client.v1.reconstruction_pb2_grpc` (the protocol ships in the torch-free client
distribution; see docs/client.md, "Packaging"): the same module object, so the descriptors are
registered once."""

import sys

import xstreamvggt_client.v1.reconstruction_pb2_grpc as _module
from xstreamvggt_client.v1.reconstruction_pb2_grpc import *  # noqa: F403  (the names, for type checkers)

sys.modules[__name__] = _module
