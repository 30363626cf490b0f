"""A limit on streaming calls in flight, in front of gRPC's handler pool, with an honest refusal.

Every streaming call (Stream; also health's Watch and reflection) holds a handler thread for its
whole life (sync server). Left to gRPC, the
pool's `maximum_concurrent_rpcs` refuses the call after the last one with a bare
RESOURCE_EXHAUSTED "Concurrent RPC limit exceeded!": no RetryInfo, no metric, and health and
GetServerInfo are refused with it. `StreamSlots` counts streaming calls itself and refuses the one
beyond `slots` with RESOURCE_EXHAUSTED + RetryInfo (reason `grpc_concurrency`); `slots` is the pool
size minus `config.UNARY_THREADS`, so unary calls and these refusals (which return at once) always
find a thread. gRPC's own limit stays as a backstop above the pool size (calls beyond the pool
wait in its queue for a thread, which the refusals and unary calls free within milliseconds).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import grpc

from .status import rich_status


class StreamSlots(grpc.ServerInterceptor):
    """Refuses a streaming call beyond `slots` in flight; `on_refuse()` is called for each refusal."""

    def __init__(self, slots: int, retry_after_s: float, on_refuse: Callable[[], None] = lambda: None) -> None:
        if slots < 1:
            raise ValueError("stream slots must be >= 1")
        self.slots = slots
        self.retry_after_s = retry_after_s
        self._on_refuse = on_refuse
        self._lock = threading.Lock()
        self._in_flight = 0

    @property
    def in_flight(self) -> int:
        with self._lock:
            return self._in_flight

    def _take(self) -> bool:
        with self._lock:
            if self._in_flight >= self.slots:
                return False
            self._in_flight += 1
            return True

    def _give(self) -> None:
        with self._lock:
            self._in_flight -= 1

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None or not (handler.request_streaming or handler.response_streaming):
            return handler  # unary calls return at once: they use the threads kept for them
        kind = "stream_stream" if handler.request_streaming and handler.response_streaming else \
            "stream_unary" if handler.request_streaming else "unary_stream"
        behavior = getattr(handler, kind)

        def counted(request: Any, context: grpc.ServicerContext) -> Any:
            # The slot is taken when the handler runs (an interceptor outside this one, e.g. the
            # bearer-token check, may replace this handler: then no slot is ever taken) and given
            # back when the call terminates, however it ends.
            if not self._take():
                self._on_refuse()
                context.abort_with_status(rich_status(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"too many streams in flight ({self.slots}, the server's stream slots); retry later",
                    self.retry_after_s))
            once = threading.Lock()

            def give_once() -> None:
                if once.acquire(blocking=False):
                    self._give()

            if not context.add_callback(give_once):  # the call already ended
                give_once()
            return behavior(request, context)

        make = getattr(grpc, f"{kind}_rpc_method_handler")
        return make(counted, request_deserializer=handler.request_deserializer,
                    response_serializer=handler.response_serializer)
