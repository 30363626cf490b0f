"""The `xstreamvggt.v1` protocol modules under their library path: each module here is the same
object as `xstreamvggt_client.v1.<name>`, where the one copy lives so that the torch-free client
distribution ships it (see docs/client.md, "Packaging")."""
