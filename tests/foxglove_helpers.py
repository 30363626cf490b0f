"""Read Foxglove data back without the Foxglove app: MCAP messages decoded with their own embedded
protobuf schemas, and a minimal WebSocket client for the live server (RFC 6455 framing, the
`foxglove.sdk.v1` subprotocol)."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
from pathlib import Path
from typing import Any


def message_class(schema_name: str, schema_data: bytes) -> Any:
    """The protobuf class of an MCAP/WebSocket schema (a serialized FileDescriptorSet)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def read_mcap(path: Path) -> list[tuple[str, str, int, Any]]:
    """Every message of an MCAP file as (topic, schema name, log time ns, decoded protobuf message)."""
    from mcap.reader import make_reader

    classes: dict[int, Any] = {}
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            if schema.id not in classes:
                classes[schema.id] = message_class(schema.name, schema.data)
            out.append((channel.topic, schema.name, message.log_time, classes[schema.id].FromString(message.data)))
    return out


class WebSocketClient:
    """Just enough of a WebSocket client to talk to a Foxglove server on loopback."""

    def __init__(self, port: int, subprotocol: str = "foxglove.sdk.v1", timeout: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        self.handshake = head.decode(errors="replace")

    def _read(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("the server closed the connection")
            data += chunk
        return data

    def receive(self) -> tuple[int, bytes]:
        """One (unfragmented) frame: (opcode, payload); 1 = text, 2 = binary."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack(">H", self._read(2))
        elif n == 127:
            (n,) = struct.unpack(">Q", self._read(8))
        return b0 & 0x0F, self._read(n)

    def send_json(self, obj: dict) -> None:
        payload = json.dumps(obj).encode()
        mask = os.urandom(4)
        header = bytes([0x81]) + (bytes([0x80 | len(payload)]) if len(payload) < 126
                                  else bytes([0x80 | 126]) + struct.pack(">H", len(payload)))
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def close(self) -> None:
        self.sock.close()
