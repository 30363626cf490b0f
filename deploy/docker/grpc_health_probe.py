#!/usr/bin/env python3
"""Container health probe: asks the server's standard gRPC health service (grpc.health.v1).

Exit status 0 when the service reports SERVING, 1 otherwise (NOT_SERVING while draining,
connection refused, timeout). Docker's HEALTHCHECK and compose run it inside the container;
Kubernetes uses its native gRPC probe instead.

    python grpc_health_probe.py [--addr HOST:PORT] [--service NAME] [--timeout SECONDS]

The address defaults to 127.0.0.1:$XSV_HEALTH_PORT (the server's probe-only health port, which
streams cannot starve), else 127.0.0.1:$XSV_PORT (50051 when unset: health on the main port).
"""

from __future__ import annotations

import argparse
import os
import sys


def probe(addr: str, service: str, timeout_s: float) -> tuple[bool, str]:
    """One Check RPC; returns (serving, human-readable status)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(addr) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
        except grpc.RpcError as e:
            return False, f"{e.code().name}: {e.details()}"
    name = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    return reply.status == health_pb2.HealthCheckResponse.SERVING, name


def main(argv: list[str] | None = None) -> int:
    port = os.environ.get("XSV_HEALTH_PORT") or os.environ.get("XSV_PORT", "50051")
    if port.lower() in ("off", "none", "-1"):  # no probe port: health on the main port
        port = os.environ.get("XSV_PORT", "50051")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--addr", default=f"127.0.0.1:{port}", help="server address HOST:PORT")
    parser.add_argument("--service", default="", help="health service name ('' = whole server)")
    parser.add_argument("--timeout", type=float, default=3.0, help="RPC deadline in seconds")
    args = parser.parse_args(argv)
    serving, status = probe(args.addr, args.service, args.timeout)
    print(f"{args.addr}: {status}")
    return 0 if serving else 1


if __name__ == "__main__":
    sys.exit(main())
