"""Channel settings shared by the sync and asyncio clients: message limits, keepalive, TLS, bearer token."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import grpc

# One 518x518 float32 result is ~6.5 MB and a raw 4K frame ~25 MB; gRPC's default is 4 MB.
DEFAULT_MAX_MESSAGE_BYTES = 128 * 1024 * 1024
# HTTP/2 keepalive: a ping after this long without traffic, and the connection is declared dead when
# its ack takes longer than the timeout; a silent network drop then fails the call (UNAVAILABLE)
# within about time + timeout instead of hanging. The server accepts pings this often
# (server/main.py: grpc.http2.min_ping_interval_without_data_ms <= this).
KEEPALIVE_TIME_S = 10.0
KEEPALIVE_TIMEOUT_S = 5.0


def _read(value: bytes | str | Path | None) -> bytes | None:
    if value is None or isinstance(value, bytes):
        return value
    return Path(value).read_bytes()


@dataclass(frozen=True)
class ChannelSettings:
    """How to reach the server.

    tls: use TLS (with `root_certificates` PEM bytes or path, else the system roots);
    client_certificate / client_key: for mutual TLS; server_name: override the name checked in the
    server certificate; token: bearer token sent as `authorization: Bearer <token>`.
    """

    target: str
    tls: bool = False
    root_certificates: bytes | str | Path | None = None
    client_certificate: bytes | str | Path | None = None
    client_key: bytes | str | Path | None = None
    server_name: str | None = None
    token: str | None = None
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    keepalive_time_s: float = KEEPALIVE_TIME_S
    keepalive_timeout_s: float = KEEPALIVE_TIMEOUT_S

    def options(self) -> list[tuple[str, object]]:
        opts: list[tuple[str, object]] = [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.keepalive_time_ms", int(self.keepalive_time_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(self.keepalive_timeout_s * 1000)),
            # gRPC >= 1.5x times out a ping ack by this one (default 1 min), not by keepalive_timeout_ms alone
            ("grpc.http2.ping_timeout_ms", int(self.keepalive_timeout_s * 1000)),
            # also ping while no call is open (an idle channel learns the link died before the next call),
            # and without a limit on pings between data frames (a long silent wait for a result)
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.max_pings_without_data", 0),
        ]
        if self.server_name:
            opts.append(("grpc.ssl_target_name_override", self.server_name))
        return opts

    def credentials(self) -> grpc.ChannelCredentials:
        return grpc.ssl_channel_credentials(
            root_certificates=_read(self.root_certificates),
            private_key=_read(self.client_key),
            certificate_chain=_read(self.client_certificate),
        )

    def open_channel(self, grpc_module=grpc):
        """A channel to `target` made by `grpc_module`: `grpc` (blocking) or `grpc.aio` (asyncio)."""
        if self.tls:
            return grpc_module.secure_channel(self.target, self.credentials(), options=self.options())
        return grpc_module.insecure_channel(self.target, options=self.options())

    def metadata(self) -> tuple[tuple[str, str], ...]:
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()

    def validate(self) -> None:
        if not self.target:
            raise ValueError("empty server address")
        if (self.client_certificate is None) != (self.client_key is None):
            raise ValueError("mutual TLS needs both a client certificate and its key")
        if self.keepalive_time_s <= 0 or self.keepalive_timeout_s <= 0:
            raise ValueError("keepalive time and timeout must be > 0 seconds")
        if (self.client_certificate is not None or self.root_certificates is not None) and not self.tls:
            raise ValueError("certificates given but TLS is off (pass tls=True)")
