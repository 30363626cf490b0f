"""Resume tokens: how a new `Stream` proves it may reattach a detached session.

A token is 192 random bits from `secrets`, sent once in `SessionAccepted`; the server keeps only
its SHA-256 (`ResumeTicket.token_hash`), so a memory dump or a log line never holds a usable
token. A session opened with a bearer token is also bound to that identity
(`auth.client_identity`): a stream presenting its resume token with another bearer token (or
none) is refused with PERMISSION_DENIED. Without a bearer token the identity is a peer address,
which changes when a phone moves between networks, so it is not checked.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import secrets
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .sessions import ServerSession

TOKEN_BYTES = 24  # 192 bits


def new_token() -> str:
    """A fresh resume token (URL-safe text, 32 characters)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def find_session(sessions: Iterable[ServerSession], token: str) -> ServerSession | None:
    """The live session whose resume token is `token` (constant-time comparison of the hashes)."""
    wanted = token_hash(token)
    found = None
    for s in sessions:
        ticket = s.resume
        if ticket is not None and not s.ended and hmac.compare_digest(ticket.token_hash, wanted):
            found = s
    return found


# ---- saved sessions (the snapshot store, see server/store.py) ----
_RECORD_VERSION = 1


@dataclass(frozen=True)
class SavedSession:
    """What a replica needs to go on with a drained session: its id, SessionOpen, counters, resume
    ticket and the library snapshot (`xstreamvggt.snapshot`)."""

    session_id: str
    open_request: bytes  # the serialized SessionOpen
    received: int
    processed: int
    dropped: int
    last_sequence: int | None
    last_result: tuple[int, int] | None  # (frame_index, sequence_number)
    identity: str
    window_s: float
    library: bytes

    def encode(self) -> bytes:
        head = json.dumps({
            "version": _RECORD_VERSION, "session_id": self.session_id,
            "open": base64.b64encode(self.open_request).decode(), "received": self.received,
            "processed": self.processed, "dropped": self.dropped, "last_sequence": self.last_sequence,
            "last_result": list(self.last_result) if self.last_result else None, "identity": self.identity,
            "window_s": self.window_s}).encode()
        return struct.pack("<I", len(head)) + head + self.library

    @classmethod
    def decode(cls, data: bytes) -> SavedSession:
        (n,) = struct.unpack_from("<I", data)
        h = json.loads(data[4:4 + n].decode())
        if h.get("version") != _RECORD_VERSION:
            raise ValueError(f"saved session record version {h.get('version')}, expected {_RECORD_VERSION}")
        last = h["last_result"]
        return cls(h["session_id"], base64.b64decode(h["open"]), int(h["received"]), int(h["processed"]),
                   int(h["dropped"]), h["last_sequence"], (int(last[0]), int(last[1])) if last else None,
                   h["identity"], float(h["window_s"]), data[4 + n:])
