"""Resume tokens: how a new `Stream` proves it may reattach a detached session.

A token is 192 random bits from `secrets`, sent once in `SessionAccepted`; the server keeps only
its SHA-256 (`ResumeTicket.token_hash`), so a memory dump or a log line never holds a usable
token. A session opened with a bearer token is also bound to that identity
(`auth.client_identity`): a stream presenting its resume token with another bearer token (or
none) is refused with PERMISSION_DENIED. Without a bearer token the identity is a peer address,
which changes when a phone moves between networks, so it is not checked.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Iterable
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
