"""Generated gRPC/protobuf stubs of the `xstreamvggt.v1` protocol (do not edit by hand), its error
details (`status_details`) and the wire vocabulary both sides share (`wire`). All torch-free: they
ship in the client distribution, and the server imports them from here.

Regenerate the stubs with `python scripts/gen_proto.py` after changing `proto/xstreamvggt/v1/*.proto`.
"""
