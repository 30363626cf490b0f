"""Optional bearer-token authentication as a server interceptor.

With a token configured, every call must carry `authorization: Bearer <token>` metadata, else
it fails with UNAUTHENTICATED. The health service stays open so that load balancers and
Kubernetes gRPC probes (which send no metadata) can check the server.
"""

from __future__ import annotations

import hashlib
import hmac

import grpc

OPEN_PREFIXES = ("/grpc.health.v1.Health/",)


def _deny(code: grpc.StatusCode, message: str):
    def handler(request, context):
        context.abort(code, message)

    return handler


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Rejects calls without the configured bearer token (constant-time comparison)."""

    def __init__(self, token: str) -> None:
        if not token:
            raise ValueError("empty bearer token")
        self._expected = f"Bearer {token}".encode()

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method or ""
        if method.startswith(OPEN_PREFIXES):
            return continuation(handler_call_details)
        supplied = ""
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                supplied = value
                break
        if supplied and hmac.compare_digest(supplied.encode(), self._expected):
            return continuation(handler_call_details)
        handler = continuation(handler_call_details)
        message = "missing bearer token" if not supplied else "invalid bearer token"
        deny = _deny(grpc.StatusCode.UNAUTHENTICATED, message)
        if handler is None:
            return None
        if handler.request_streaming and handler.response_streaming:
            return grpc.stream_stream_rpc_method_handler(
                lambda it, ctx: deny(None, ctx),
                request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer)
        if handler.request_streaming:
            return grpc.stream_unary_rpc_method_handler(
                lambda it, ctx: deny(None, ctx), request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer)
        if handler.response_streaming:
            return grpc.unary_stream_rpc_method_handler(
                deny, request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer)
        return grpc.unary_unary_rpc_method_handler(
            deny, request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer)


def client_identity(metadata, peer: str) -> str:
    """Who a call is from, for per-client quotas: its bearer token (hashed: never kept in clear),
    else its peer address without the port ('ipv4:10.0.0.7', 'ipv6:[::1]', 'unix:...')."""
    for key, value in metadata or ():
        if key == "authorization" and value:
            return "token:" + hashlib.sha256(str(value).encode()).hexdigest()[:16]
    kind, _, address = (peer or "").partition(":")
    if kind in ("ipv4", "ipv6") and address.rfind(":") > address.rfind("]"):
        address = address[:address.rfind(":")]
    return f"{kind}:{address}" if address else kind or "unknown"
