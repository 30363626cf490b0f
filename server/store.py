"""Snapshot stores: where a draining server leaves its resumable sessions for any replica to
resume (`--snapshot-store URL`).

    file:///shared/dir    one file per session in a directory (e.g. a shared volume)
    redis://host:6379/0   Redis (the `redis` client), one key per session with a TTL

Keys are the SHA-256 of the session's resume token (`resume.token_hash`), never the token. Every
entry expires after its TTL (the resume window): a file store writes its expiry into the file
and drops expired files when it reads them; Redis expires the key itself.
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path
from typing import Protocol
from urllib.parse import unquote, urlparse

_EXPIRY = struct.Struct("<d")  # file store: unix time the entry expires, then the data


# Seconds a Redis connect or command may take: a drain saves its sessions one after the other within its grace
# period, and a resume waits for its lookup.
REDIS_TIMEOUT_S = 5.0


class SnapshotStore(Protocol):
    url: str

    def ping(self) -> None:
        """Raise if the store cannot be reached now (the server starts anyway, and says so)."""

    def put(self, key: str, data: bytes, ttl_s: float) -> None:
        """Store `data` under `key` for `ttl_s` seconds (replacing any earlier value)."""

    def take(self, key: str) -> bytes | None:
        """The data under `key`, removed from the store (None if absent or expired)."""


class FileStore:
    """A directory; writes are atomic (temporary file + rename), so a reader never sees half an entry."""

    def __init__(self, directory: Path, url: str) -> None:
        self.dir, self.url = directory, url
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"--snapshot-store {url}: cannot create the folder {directory}: "
                             f"{e.strerror or e}") from None

    def ping(self) -> None:
        """Nothing to reach: the folder exists (made at start)."""

    def _path(self, key: str) -> Path:
        if not key.isalnum():
            raise ValueError(f"bad snapshot key {key!r}")
        return self.dir / f"{key}.xsvsession"

    def put(self, key: str, data: bytes, ttl_s: float) -> None:
        path = self._path(key)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
        tmp.write_bytes(_EXPIRY.pack(time.time() + ttl_s) + data)
        os.replace(tmp, path)

    def take(self, key: str) -> bytes | None:
        path = self._path(key)
        claimed = path.with_name(f".{path.name}.{os.getpid()}.taken")
        try:
            os.replace(path, claimed)  # atomic: one replica wins a resume
        except FileNotFoundError:
            return None
        try:
            raw = claimed.read_bytes()
        finally:
            claimed.unlink(missing_ok=True)
        (expires,) = _EXPIRY.unpack_from(raw)
        return raw[_EXPIRY.size:] if time.time() <= expires else None


class RedisStore:
    """Redis, through a client that connects on its first command and reconnects after a failure: a
    Redis down at start or in between costs the saves and restores tried meanwhile, not the server."""

    def __init__(self, url: str) -> None:
        import redis  # optional dependency (the `redis` extra)

        self.url = url
        self._r = redis.Redis.from_url(url, socket_connect_timeout=REDIS_TIMEOUT_S, socket_timeout=REDIS_TIMEOUT_S)

    def ping(self) -> None:
        self._r.ping()

    def put(self, key: str, data: bytes, ttl_s: float) -> None:
        self._r.set(f"xstreamvggt:session:{key}", data, px=max(1, int(ttl_s * 1000)))

    def take(self, key: str) -> bytes | None:
        value = self._r.getdel(f"xstreamvggt:session:{key}")
        return bytes(value) if value is not None else None  # type: ignore[arg-type]


def store_kind(store: SnapshotStore) -> str:
    """The store's URL scheme ("file", "redis"), for log events (the URL may hold a password)."""
    return store.url.split("://")[0]


def open_store(url: str) -> SnapshotStore:
    """The store for `url` (file:///dir or redis://...); ValueError naming what is wrong with the URL (a
    Redis that does not answer is not: `ping` says that, and the server starts without it)."""
    parsed = urlparse(url)
    if parsed.scheme == "file":
        if parsed.netloc not in ("", "localhost"):
            raise ValueError(f"--snapshot-store {url}: a file URL names a local directory (file:///path)")
        return FileStore(Path(unquote(parsed.path)), url)
    if parsed.scheme in ("redis", "rediss", "unix"):
        try:
            return RedisStore(url)
        except ImportError:
            raise ValueError("--snapshot-store redis://... needs the `redis` package (pip install redis)") from None
        except ValueError as e:  # a URL redis cannot parse
            raise ValueError(f"--snapshot-store {url}: {e}") from None
    raise ValueError(f"--snapshot-store must be file:///dir or redis://host:port/db, got {url!r}")
