"""The gRPC service: proto I/O, request validation and status codes.

Each `Stream` call runs on a handler thread of the sync gRPC server (see docs/server.md for why
sync) in two steps: `_open` reads and validates the `SessionOpen`, asks admission for the
reservation, builds the library session and registers it (or ends the call with a status from
the builders below); then a reader thread decodes and queues frames while `_pump` sends the
session's outbox (encodes results) until its final status. A frame is checked from its header,
then decoded in the server's bounded decode pool (`decode.py`). The model runs only on the
batching worker.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import grpc

from xstreamvggt import __version__, images, wire
from xstreamvggt.v1 import reconstruction_pb2 as pb, reconstruction_pb2_grpc as pb_grpc

from . import codec, resume
from .admission import AdmissionController, Cancelled, Refused
from .auth import client_identity
from .config import ServerConfig
from .decode import DecodePool, decode_reservation
from .logs import event
from .sessions import (
    Counters,
    InvalidTransition,
    Outcome,
    PendingFrame,
    ResumeTicket,
    ServerSession,
    SessionRegistry,
    SessionSpec,
    SessionState,
)
from .sizing import Reservation, Sizer, session_reservation
from .status import rich_status
from .store import open_store, store_kind

if TYPE_CHECKING:
    import torch

    from xstreamvggt.model.streamvggt import StreamVGGT
    from xstreamvggt.session import StreamingSession

    from .metrics import Metrics

log = logging.getLogger("xstreamvggt.server")

ALL_OUTPUTS = wire.OUTPUTS.values
MAX_LABEL = 128
HALF_CLOSE_CONFIRM_S = 0.2  # SessionClose ends at once; a bare half-close is confirmed after this
RESUME_TAKEOVER_S = 2.0  # a resume waits this long for the old stream of its session to let go


class InvalidRequest(Exception):
    def __init__(self, message: str, code: grpc.StatusCode = grpc.StatusCode.INVALID_ARGUMENT) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class OpenFailed(Exception):
    """A stream that cannot open: the call ends with `status` (None: the client is gone, end quietly)."""

    def __init__(self, status: grpc.Status | None) -> None:
        super().__init__(status.details if status is not None else "the client left")
        self.status = status


@dataclass
class OpenedSession:
    """An admitted, registered session and the `SessionAccepted` to send first."""

    session: ServerSession
    accepted: pb.ServerMessage
    cancelled: threading.Event  # set when the call ends (gRPC's termination callback)
    attachment: int  # `ServerSession.attachment` of this stream


# ---- status builders (what a refused open says) ----
def refused_status(refusal: Refused) -> grpc.Status:
    """Admission said no: UNAVAILABLE while draining (go elsewhere), else RESOURCE_EXHAUSTED, with
    RetryInfo when retrying can help."""
    code = grpc.StatusCode.UNAVAILABLE if refusal.reason == "draining" else grpc.StatusCode.RESOURCE_EXHAUSTED
    return rich_status(code, refusal.message, refusal.retry_after_s)


def unopened_status(cfg: ServerConfig) -> grpc.Status:
    """Too many streams are waiting to send their SessionOpen: RESOURCE_EXHAUSTED + RetryInfo."""
    return rich_status(grpc.StatusCode.RESOURCE_EXHAUSTED,
                       f"too many streams ({cfg.unopened_limit}) have not sent their SessionOpen yet; retry",
                       cfg.retry_after_s)


def parse_open(req: pb.SessionOpen, cfg: ServerConfig, patch_size: int, img_size: int) -> SessionSpec:
    """Validate a SessionOpen against the server's limits and fill in defaults."""
    c = req.cache
    if not wire.POLICIES.known(c.policy):
        raise InvalidRequest(f"unknown cache policy value {c.policy}")
    try:
        cache = wire.cache_config_from_proto(c, cfg.default_cache)
    except ValueError as e:
        raise InvalidRequest(f"bad cache settings: {e}") from None
    policy = cache.policy
    if cache.bounded and cache.max_tokens > cfg.max_cache_tokens:
        raise InvalidRequest(f"cache max_tokens {cache.max_tokens} exceeds the server's limit "
                             f"{cfg.max_cache_tokens}")
    if policy == "full":
        if not cfg.allow_full_policy:
            raise InvalidRequest("the full (unbounded) cache policy is disabled on this server")
        if not c.max_frames:
            raise InvalidRequest("the full cache policy is unbounded: set cache.max_frames to size it "
                                 "(xstreamvggt stream: --cache-frames N)")
        if c.max_frames > cfg.max_full_frames:
            raise InvalidRequest(f"cache.max_frames {c.max_frames} exceeds the server's limit "
                                 f"{cfg.max_full_frames} for the full policy")
    for o in req.outputs:
        if o == pb.OUTPUT_UNSPECIFIED or not wire.OUTPUTS.known(o):
            raise InvalidRequest(f"unknown output value {o}")
    outputs = tuple(sorted(set(req.outputs))) or ALL_OUTPUTS
    if not wire.PRECISIONS.known(req.precision):
        raise InvalidRequest(f"unknown precision value {req.precision}")
    precision = req.precision or pb.PRECISION_FLOAT32
    if len(req.client_label) > MAX_LABEL:
        raise InvalidRequest(f"client_label is longer than {MAX_LABEL} characters")
    w, h = req.frame_width, req.frame_height
    if w < 1 or h < 1:
        raise InvalidRequest("frame_width and frame_height are required (the size of every frame)")
    if w * h > cfg.max_frame_pixels:
        raise InvalidRequest(f"frames of {w}x{h} = {w * h} pixels exceed the server's limit of "
                             f"{cfg.max_frame_pixels}")
    if not wire.RESIZE_MODES.known(req.resize_mode):
        raise InvalidRequest(f"unknown resize mode value {req.resize_mode}")
    mode = wire.RESIZE_MODES.name(req.resize_mode, default=cfg.default_resize_mode)
    target = req.target_size or cfg.default_target_size
    if mode != "none":
        try:
            images.check_target(target, patch_size, images.max_target_size(img_size), name="target_size")
        except ValueError as e:
            raise InvalidRequest(str(e)) from None
    elif w % patch_size or h % patch_size:
        raise InvalidRequest(f"resize mode NONE needs frames whose sides are multiples of {patch_size}, "
                             f"got {w}x{h}")
    if not wire.BACKPRESSURE.known(req.backpressure):
        raise InvalidRequest(f"unknown backpressure policy value {req.backpressure}")
    timeout = req.admission_timeout_ms / 1000.0 if req.admission_timeout_ms else cfg.admission_timeout_s
    return SessionSpec(
        cache=cache, max_frames=int(c.max_frames), outputs=outputs, precision=precision,
        label=req.client_label, frame_hw=(h, w), input_hw=codec.model_input_size(h, w, mode, target),
        resize_mode=mode, target_size=target,
        backpressure=req.backpressure or pb.BACKPRESSURE_POLICY_WAIT,
        wait_for_admission=req.wait_for_admission,
        admission_timeout_s=min(timeout, cfg.max_admission_timeout_s))


def result_message(spec: SessionSpec, outcome: Outcome) -> pb.ServerMessage:
    """Encode one library FrameResult as the wire message, with the outputs the client asked for."""
    r, f = outcome.result, outcome.frame
    msg = pb.ServerMessage()
    fr = msg.result
    fr.sequence_number = f.sequence_number
    fr.frame_index = int(r.frame_index)
    fr.client_timestamp_us = f.client_timestamp_us
    fr.queue_seconds = outcome.queue_seconds
    fr.compute_seconds = outcome.compute_seconds
    fr.batch_size = outcome.batch_size
    fr.cache_len_global.extend(int(x) for x in r.cache_len_global)
    fr.cache_len_camera.extend(int(x) for x in r.cache_len_camera)
    fr.cache_bytes = int(r.cache_bytes)
    dense = pb.DTYPE_FLOAT16 if spec.precision == pb.PRECISION_FLOAT16 else pb.DTYPE_FLOAT32
    wanted = set(spec.outputs)
    if pb.OUTPUT_DEPTH in wanted:
        wire.fill_tensor(fr.depth, r.depth, dense)
    if pb.OUTPUT_DEPTH_CONF in wanted:
        wire.fill_tensor(fr.depth_conf, r.depth_conf, dense)
    if pb.OUTPUT_WORLD_POINTS in wanted:
        wire.fill_tensor(fr.world_points, r.world_points, dense)
    if pb.OUTPUT_WORLD_POINTS_CONF in wanted:
        wire.fill_tensor(fr.world_points_conf, r.world_points_conf, dense)
    if pb.OUTPUT_CAMERA in wanted:
        wire.fill_tensor(fr.camera.pose_enc, r.pose_enc, pb.DTYPE_FLOAT32)
        wire.fill_tensor(fr.camera.extrinsic, r.extrinsic, pb.DTYPE_FLOAT32)
        wire.fill_tensor(fr.camera.intrinsic, r.intrinsic, pb.DTYPE_FLOAT32)
    return msg


def accepted_message(service: ReconstructionService, session: ServerSession, waited_s: float) -> pb.ServerMessage:
    """The `SessionAccepted` of a session admitted after `waited_s` seconds in the queue."""
    spec, res, cfg = session.spec, session.reservation, service.cfg
    assert res is not None
    return pb.ServerMessage(accepted=pb.SessionAccepted(
        session_id=session.id, granted_budget_bytes=res.total_bytes, cache_budget_bytes=res.cache_bytes,
        workspace_bytes=res.workspace_bytes, cache=wire.cache_settings_message(spec.cache, spec.max_frames),
        model=service.model_info, input_height=spec.input_hw[0], input_width=spec.input_hw[1],
        outputs=spec.outputs, precision=spec.precision, max_pending_frames=cfg.max_pending_frames,
        backpressure=spec.backpressure, idle_timeout_ms=int(cfg.idle_timeout_s * 1000),
        admission_wait_ms=int(waited_s * 1000), resume_window_ms=int(cfg.resume_window_s * 1000),
        frames_received=session.counters.received, last_sequence_number_received=session.last_sequence or 0,
        frames_processed=session.counters.processed))


def _short_error(error: Exception) -> str:
    """One line for a log field or a status message: the exception's type and message."""
    return f"{type(error).__name__}: {error}".splitlines()[0][:300]


def refused_resume(code: grpc.StatusCode, message: str, retry_after_s: float | None = None) -> OpenFailed:
    return OpenFailed(rich_status(code, message, retry_after_s))


class ReconstructionService(pb_grpc.ReconstructionServicer):
    """Implements `xstreamvggt.v1.Reconstruction`."""

    def __init__(self, cfg: ServerConfig, model: StreamVGGT, device_name: str, admission: AdmissionController,
                 registry: SessionRegistry, metrics: Metrics, wake_worker: Callable[[], None],
                 info_extra: Callable[[], dict[str, Any]] | None = None, sizer: Sizer | None = None,
                 decode_pool: DecodePool | None = None) -> None:
        self.cfg = cfg
        self.model = model
        self.model_cfg = model.cfg
        self.device_name = device_name
        self.admission = admission
        self.registry = registry
        self.metrics = metrics
        self._wake_worker = wake_worker
        self._info_extra = info_extra or (lambda: {})
        self._sizer = sizer
        self.decode_pool = decode_pool or DecodePool(decode_reservation(cfg))
        self.store = open_store(cfg.snapshot_store) if cfg.snapshot_store else None
        if self.store is not None:
            try:
                self.store.ping()
            except Exception as e:  # serve on: the store is needed only by drains and by resumes from it
                event("snapshot_store_unreachable", level=logging.WARNING, store=store_kind(self.store),
                      error=_short_error(e), effect="drains cannot save sessions and saved sessions cannot be "
                      "restored until it answers; the server serves meanwhile")
        self._unopened = 0  # streams waiting for their SessionOpen (each holds a handler thread)
        self._unopened_lock = threading.Lock()
        self.model_info = pb.ModelInfo(
            name=cfg.model.name, num_parameters=sum(p.numel() for p in model.parameters()),
            dtype=cfg.dtype, img_size=self.model_cfg.img_size, patch_size=self.model_cfg.patch_size,
            global_layers=self.model_cfg.aggregator.depth,
            camera_layers=self.model_cfg.camera_head.trunk_depth if self.model_cfg.camera_head else 0)

    # ---- helpers ----
    def _spec(self, req: pb.SessionOpen) -> tuple[SessionSpec, Reservation]:
        spec = parse_open(req, self.cfg, self.model_cfg.patch_size, self.model_cfg.img_size)
        try:
            res = self._sizer.reservation(spec.cache, spec.input_hw, spec.max_frames or None) if self._sizer \
                else session_reservation(self.model_cfg, spec.cache, spec.input_hw, self.cfg.dtype_bytes,
                                         spec.max_frames or None)
        except ValueError as e:
            raise InvalidRequest(f"cannot size the session: {e}") from None
        return spec, res

    def _budget_message(self, res: Reservation) -> pb.Budget:
        return pb.Budget(total_bytes=res.total_bytes, cache_bytes=res.cache_bytes,
                         workspace_bytes=res.workspace_bytes, cache_parts=res.cache_parts,
                         input_height=res.input_hw[0], input_width=res.input_hw[1],
                         tokens_per_frame=res.tokens_per_frame)

    # ---- unary ----
    def GetServerInfo(self, request: pb.GetServerInfoRequest, context) -> pb.ServerInfo:
        extra = self._info_extra()
        info = pb.ServerInfo(
            version=__version__, model=self.model_info,
            device=pb.DeviceInfo(name=self.device_name, description=extra.get("device_description", ""),
                                 memory_allocated_bytes=int(extra.get("device_memory_allocated", 0))),
            capacity_bytes=self.admission.ledger.capacity, reserved_bytes=self.admission.ledger.reserved,
            cache_bytes_in_use=self.registry.cache_bytes_in_use(), sessions_active=self.admission.active,
            sessions_capacity=self.admission.session_limit, sessions_free=self.admission.sessions_free(),
            admission_queue_length=self.admission.queue_length, draining=self.admission.draining,
            measured_fps=float(extra.get("measured_fps", 0.0)), target_fps_per_session=self.cfg.target_fps,
            weights_bytes=int(extra.get("weights_bytes", 0)), device_bytes=int(extra.get("device_bytes", 0)),
            batch_workspace_bytes=int(extra.get("batch_workspace_bytes", 0)),
            limits=pb.Limits(
                max_frame_pixels=self.cfg.max_frame_pixels, max_receive_message_bytes=self.cfg.max_message_bytes,
                max_send_message_bytes=self.cfg.max_message_bytes, max_cache_tokens=self.cfg.max_cache_tokens,
                full_policy_allowed=self.cfg.allow_full_policy, max_full_frames=self.cfg.max_full_frames,
                max_pending_frames=self.cfg.max_pending_frames,
                default_cache=wire.cache_settings_message(self.cfg.default_cache),
                max_session_bytes=self.admission.max_session_bytes,
                max_sessions_per_client=self.cfg.max_sessions_per_client,
                default_target_size=self.cfg.default_target_size,
                default_resize_mode=wire.RESIZE_MODES.value(self.cfg.default_resize_mode)))
        if request.HasField("session"):
            try:
                _spec, res = self._spec(request.session)
            except InvalidRequest as e:
                context.abort(e.code, e.message)
            info.budget.CopyFrom(self._budget_message(res))
            info.sessions_free = self.admission.sessions_free(res.total_bytes)
            info.sessions_fit = self.admission.sessions_fit(res.total_bytes)
        return info

    # ---- streaming ----
    def Stream(self, request_iterator: Iterator[pb.ClientMessage],
               context: grpc.ServicerContext) -> Iterator[pb.ServerMessage]:
        try:
            opened = self._open(request_iterator, context)
        except OpenFailed as failed:
            if failed.status is not None:
                context.abort_with_status(failed.status)
            return
        yield opened.accepted
        reader = threading.Thread(target=self._read,
                                  args=(opened.session, request_iterator, opened.cancelled, opened.attachment),
                                  name=f"xsv-reader-{opened.session.id}", daemon=True)
        opened.session.reader = reader
        reader.start()
        yield from self._pump(opened.session, context, opened.attachment)

    def _open(self, request_iterator: Iterator[pb.ClientMessage], context: grpc.ServicerContext) -> OpenedSession:
        """Read and validate the SessionOpen, admit, build and register the session.

        Raises OpenFailed with the status the call ends with (None: the client is gone)."""
        first = self._first_message(request_iterator)
        if isinstance(first, grpc.RpcError):
            raise OpenFailed(None)
        if isinstance(first, OpenFailed):
            raise first
        if first.open.resume_token:
            return self._resume(first.open, context)
        try:
            spec, res = self._spec(first.open)
        except InvalidRequest as e:
            self.metrics.reject("invalid")
            event("session_refused", reason="invalid", message=e.message, label=first.open.client_label[:MAX_LABEL])
            raise OpenFailed(rich_status(e.code, e.message)) from None

        session_id = uuid.uuid4().hex[:16]
        cancelled = threading.Event()
        context.add_callback(cancelled.set)
        identity = client_identity(context.invocation_metadata(), context.peer())
        try:
            waited = self.admission.admit(session_id, res.total_bytes, wait=spec.wait_for_admission,
                                          timeout_s=spec.admission_timeout_s, cancelled=cancelled,
                                          identity=identity)
        except Cancelled:
            raise OpenFailed(None) from None
        except Refused as r:
            self.metrics.reject(r.reason)
            event("session_refused", reason=r.reason, message=r.message, label=spec.label,
                  budget_bytes=res.total_bytes)
            raise OpenFailed(refused_status(r)) from None

        session = ServerSession(session_id, spec, res, self._build_stream(session_id, spec),
                                self.cfg.max_pending_frames, self.metrics, on_finalize=self._finalize,
                                wake_worker=self._wake_worker)
        token = ""
        if first.open.resumable and self.cfg.resume_window_s > 0:
            token = resume.new_token()
            session.resume = ResumeTicket(resume.token_hash(token), identity, self.cfg.resume_window_s)
            session.open_request = first.open.SerializeToString()
            if self.store is not None:
                session.on_drained = self._save_drained
        self.registry.add(session)
        attachment = session.attachment

        def on_call_done() -> None:  # a broken stream: end the session, or detach it (resumable)
            session.stream_broke(attachment)

        context.add_callback(on_call_done)
        if cancelled.is_set():  # gone while we were opening
            session.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "the client cancelled")
            raise OpenFailed(None)
        event("session_start", session_id=session_id, label=spec.label, budget_bytes=res.total_bytes,
              cache_bytes=res.cache_bytes, workspace_bytes=res.workspace_bytes, policy=spec.cache.policy,
              max_tokens=spec.cache.max_tokens, kv_bits=spec.cache.kv_bits,
              input=f"{spec.input_hw[1]}x{spec.input_hw[0]}", admission_wait_s=round(waited, 4),
              peer=context.peer(), resumable=bool(token))
        accepted = accepted_message(self, session, waited)
        accepted.accepted.resume_token = token
        return OpenedSession(session, accepted, cancelled, attachment)

    def _resume(self, req: pb.SessionOpen, context: grpc.ServicerContext) -> OpenedSession:
        """Reattach the detached session of `req.resume_token` to this stream (see docs/server.md,
        Resume). Raises OpenFailed: NOT_FOUND (unknown, expired or ended), PERMISSION_DENIED
        (another client's), UNAVAILABLE + RetryInfo (its old stream has not let go yet)."""
        session = resume.find_session(self.registry.snapshot(), req.resume_token)
        if session is None and self.store is not None:
            if self.admission.draining:  # leave the saved session in the store for another replica
                self.metrics.session_resumes.labels(outcome="busy").inc()
                raise refused_resume(grpc.StatusCode.UNAVAILABLE, "the server is draining; resume elsewhere",
                                     self.cfg.retry_after_s)
            try:
                saved = self.store.take(resume.token_hash(req.resume_token))
            except Exception as e:  # Redis down: the client retries (UNAVAILABLE) while its session stays saved
                self._store_error("restore", None, e)
                raise refused_resume(grpc.StatusCode.UNAVAILABLE, "the snapshot store is unreachable, so the "
                                     f"saved session cannot be looked up ({_short_error(e)}); retry",
                                     self.cfg.retry_after_s) from None
            if saved is not None:
                return self._resume_saved(req, resume.SavedSession.decode(saved), context)
        if session is None or session.resume is None:
            self.metrics.session_resumes.labels(outcome="not_found").inc()
            raise refused_resume(grpc.StatusCode.NOT_FOUND,
                                 "unknown or expired resume token: the session ended or its resume window "
                                 "passed; open a new session")
        identity = client_identity(context.invocation_metadata(), context.peer())
        if session.resume.identity.startswith("token:") and identity != session.resume.identity:
            self.metrics.session_resumes.labels(outcome="permission_denied").inc()
            raise refused_resume(grpc.StatusCode.PERMISSION_DENIED,
                                 "this resume token belongs to another client's session")
        # The old stream may not have noticed the break yet (the client saw it first): give its
        # reader a moment to fail, so that every frame it received is counted before we answer.
        deadline = time.monotonic() + RESUME_TAKEOVER_S
        while session.state is SessionState.ACTIVE and time.monotonic() < deadline:
            time.sleep(0.02)
        old_reader = session.reader
        if old_reader is not None:
            old_reader.join(max(0.0, deadline - time.monotonic()))
        cancelled = threading.Event()
        context.add_callback(cancelled.set)
        try:
            if old_reader is not None and old_reader.is_alive():
                raise InvalidTransition("the old stream's reader is still running")
            attachment = session.reattach(int(req.next_frame_index))
        except InvalidTransition:
            if session.ended:
                self.metrics.session_resumes.labels(outcome="not_found").inc()
                raise refused_resume(grpc.StatusCode.NOT_FOUND, "the session ended before it could be resumed; "
                                     "open a new session") from None
            self.metrics.session_resumes.labels(outcome="busy").inc()
            raise refused_resume(grpc.StatusCode.UNAVAILABLE,
                                 f"session {session.id} is still attached to its previous stream; retry",
                                 self.cfg.retry_after_s) from None
        context.add_callback(lambda: session.stream_broke(attachment))
        self.metrics.session_resumes.labels(outcome="resumed").inc()
        event("session_resumed", session_id=session.id, label=session.spec.label, peer=context.peer(),
              frames_received=session.counters.received, frames_processed=session.counters.processed,
              next_frame_index=int(req.next_frame_index))
        accepted = accepted_message(self, session, 0.0)
        accepted.accepted.resumed = True
        if cancelled.is_set():  # gone while we were resuming
            session.stream_broke(attachment)
            raise OpenFailed(None)
        return OpenedSession(session, accepted, cancelled, attachment)

    def _save_drained(self, session: ServerSession) -> bool:
        """A drain finished `session`: write it to the snapshot store (True when saved)."""
        ticket, store = session.resume, self.store
        if ticket is None or store is None or session.stream.failed is not None:
            return False
        t0 = time.monotonic()
        record = resume.SavedSession(
            session.id, session.open_request, session.counters.received, session.counters.processed,
            session.counters.dropped, session.last_sequence, session.last_result, ticket.identity, ticket.window_s,
            session.stream.snapshot()).encode()
        try:
            store.put(ticket.token_hash, record, ticket.window_s)
        except Exception as e:  # the session then ends as an unsaved drain ("reconnect to continue")
            self._store_error("save", session.id, e)
            return False
        self.metrics.snapshot_bytes.inc(len(record))
        self.metrics.snapshot_latency.observe(time.monotonic() - t0)
        event("session_saved", session_id=session.id, bytes=len(record), store=store_kind(store),
              seconds=round(time.monotonic() - t0, 3))
        return True

    def _store_error(self, operation: str, session_id: str | None, error: Exception) -> None:
        """Count and log one failed save or restore (operators alert on the counter)."""
        assert self.store is not None
        self.metrics.snapshot_store_errors.labels(operation=operation).inc()
        event("snapshot_store_error", level=logging.ERROR, operation=operation, session_id=session_id,
              store=store_kind(self.store), error=_short_error(error))

    def _resume_saved(self, req: pb.SessionOpen, saved: resume.SavedSession,
                      context: grpc.ServicerContext) -> OpenedSession:
        """Rebuild a session another replica saved when it drained (same id, caches, counters)."""
        from xstreamvggt.session import StreamingSession
        from xstreamvggt.snapshot import SnapshotError

        identity = client_identity(context.invocation_metadata(), context.peer())
        if saved.identity.startswith("token:") and identity != saved.identity:
            self.metrics.session_resumes.labels(outcome="permission_denied").inc()
            raise refused_resume(grpc.StatusCode.PERMISSION_DENIED,
                                 "this resume token belongs to another client's session")
        open_req = pb.SessionOpen.FromString(saved.open_request)
        try:
            spec, res = self._spec(open_req)
        except InvalidRequest as e:
            raise refused_resume(grpc.StatusCode.FAILED_PRECONDITION,
                                 f"this server cannot take the saved session: {e.message}") from None
        cancelled = threading.Event()
        context.add_callback(cancelled.set)
        try:
            waited = self.admission.admit(saved.session_id, res.total_bytes, wait=True,
                                          timeout_s=spec.admission_timeout_s, cancelled=cancelled, identity=identity)
        except Cancelled:
            raise OpenFailed(None) from None
        except Refused as r:
            self.metrics.reject(r.reason)
            raise OpenFailed(refused_status(r)) from None
        try:
            stream = StreamingSession.restore(self.model, saved.library, cache_config=spec.cache)
        except SnapshotError as e:
            self.admission.release(saved.session_id)
            raise refused_resume(grpc.StatusCode.FAILED_PRECONDITION,
                                 f"cannot restore the saved session here: {e}") from None
        session = ServerSession(saved.session_id, spec, res, stream, self.cfg.max_pending_frames, self.metrics,
                                on_finalize=self._finalize, wake_worker=self._wake_worker)
        session.resume = ResumeTicket(resume.token_hash(req.resume_token), saved.identity, saved.window_s)
        session.open_request = saved.open_request
        session.on_drained = self._save_drained
        session.restored(Counters(saved.received, saved.processed, saved.dropped), saved.last_sequence,
                         saved.last_result, int(req.next_frame_index))
        self.registry.add(session)
        attachment = session.attachment
        context.add_callback(lambda: session.stream_broke(attachment))
        self.metrics.session_resumes.labels(outcome="restored").inc()
        event("session_restored", session_id=session.id, label=spec.label, frames_processed=saved.processed,
              admission_wait_s=round(waited, 4), peer=context.peer())
        accepted = accepted_message(self, session, waited)
        accepted.accepted.resumed = True
        accepted.accepted.resume_token = req.resume_token
        if cancelled.is_set():
            session.stream_broke(attachment)
            raise OpenFailed(None)
        return OpenedSession(session, accepted, cancelled, attachment)

    def _build_stream(self, session_id: str, spec: SessionSpec) -> StreamingSession:
        """The library session of an admitted stream; on failure its reservation goes back and
        OpenFailed says why."""
        from xstreamvggt.session import StreamingSession

        try:
            return StreamingSession(self.model, cache_config=spec.cache, dtype=self.cfg.dtype)
        except (ValueError, NotImplementedError) as e:
            self.admission.release(session_id)
            self.metrics.reject("invalid")
            code = grpc.StatusCode.UNIMPLEMENTED if isinstance(e, NotImplementedError) else \
                grpc.StatusCode.INVALID_ARGUMENT
            raise OpenFailed(rich_status(code, f"cannot open the session: {e}")) from None
        except Exception as e:  # out of memory despite the reservation, or a library bug
            self.admission.release(session_id)
            log.exception("opening session %s failed", session_id)
            raise OpenFailed(rich_status(grpc.StatusCode.INTERNAL, f"cannot open the session: {e}")) from None

    def _pump(self, session: ServerSession, context: grpc.ServicerContext,
              attachment: int) -> Iterator[pb.ServerMessage]:
        """Send the session's outbox in order until its final status (which sets the call's status),
        or until the session detaches from this stream or another stream resumes it."""
        encode_failed = False
        while True:
            item = session.outbox.get(stop=lambda: not session.attached_to(attachment))
            if item is None:  # this stream lost the session: its call is over
                return
            if isinstance(item, Outcome):
                if session.resume is not None:
                    session.took(item, self.cfg.resume_replay_frames)
                if encode_failed:  # results after a gap would break the in-order promise
                    session.delivered()
                    continue
                try:
                    msg = result_message(session.spec, item)
                except Exception as e:  # a bug on the way out: a clear status, and the session is freed
                    log.exception("encoding a result of session %s failed", session.id)
                    encode_failed = True
                    session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL,
                                f"cannot encode the result of frame {item.frame.sequence_number}: {e}")
                    session.delivered()
                    continue
                self.metrics.end_to_end_latency.observe(time.monotonic() - item.frame.arrived)
                try:
                    yield msg  # returns once gRPC took it (flow control): then the next frame may run
                finally:  # also when gRPC drops this generator (the call broke): the worker goes on
                    session.delivered()
                continue
            yield item
            if item.WhichOneof("kind") == "status":
                info = session.end_info
                if info is not None and info.code != grpc.StatusCode.OK:
                    context.set_code(info.code)
                    context.set_details(info.message)
                return

    def _first_message(self, request_iterator: Iterator[pb.ClientMessage]
                       ) -> pb.ClientMessage | grpc.RpcError | OpenFailed:
        """The first client message if it is a SessionOpen, the RpcError if the call broke, else
        OpenFailed: the stream ended first, sent something else, sent nothing within
        `--open-timeout`, or too many streams are waiting to open already (a silent stream must
        not hold a handler thread, and with it one of gRPC's concurrent-call slots, for long)."""
        with self._unopened_lock:
            if self._unopened >= self.cfg.unopened_limit:
                self.metrics.reject("unopened")
                return OpenFailed(unopened_status(self.cfg))
            self._unopened += 1
        box: queue.Queue[pb.ClientMessage | grpc.RpcError | None] = queue.Queue(maxsize=1)

        def read_first() -> None:
            try:
                box.put(next(request_iterator))
            except StopIteration:
                box.put(None)
            except grpc.RpcError as e:
                box.put(e)
            except Exception as e:  # e.g. the call ended under the reader: treat as broken
                box.put(grpc.RpcError(str(e)))

        threading.Thread(target=read_first, name="xsv-open-reader", daemon=True).start()
        try:
            first = box.get(timeout=self.cfg.open_timeout_s or None)
        except queue.Empty:
            return OpenFailed(rich_status(grpc.StatusCode.DEADLINE_EXCEEDED,
                                          f"no SessionOpen within {self.cfg.open_timeout_s:g} s (open timeout)"))
        finally:
            with self._unopened_lock:
                self._unopened -= 1
        if first is None:
            return OpenFailed(rich_status(grpc.StatusCode.INVALID_ARGUMENT, "the stream ended before a SessionOpen"))
        if isinstance(first, pb.ClientMessage) and first.WhichOneof("kind") != "open":
            return OpenFailed(rich_status(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"the first message must be a SessionOpen, got {first.WhichOneof('kind') or 'nothing'}"))
        return first

    def _read(self, session: ServerSession, request_iterator, cancelled: threading.Event, attachment: int) -> None:
        """Reader thread: validate, decode and queue the session's frames."""
        spec = session.spec
        h, w = spec.frame_hw
        try:
            for msg in request_iterator:
                if session.ended or not session.attached_to(attachment):
                    return
                kind = msg.WhichOneof("kind")
                if kind == "frame":
                    if not self._accept_frame(session, msg.frame, w, h):
                        return
                elif kind == "close":
                    if msg.close.abandon:  # given up: no results wanted, nothing kept for a resume
                        session.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED,
                                    "the client abandoned the session (SessionClose.abandon)")
                    else:
                        session.finish_input()
                    return
                elif kind == "open":
                    session.end(pb.END_REASON_ERROR, grpc.StatusCode.FAILED_PRECONDITION,
                                "a second SessionOpen on an open session")
                    return
                else:
                    session.end(pb.END_REASON_ERROR, grpc.StatusCode.INVALID_ARGUMENT,
                                "empty ClientMessage (set open, frame or close)")
                    return
            # A cancelled call can end the request iterator before gRPC reports the cancellation:
            # give the termination callback a moment before taking it as a half-close.
            if cancelled.wait(HALF_CLOSE_CONFIRM_S):
                raise grpc.RpcError()
            if session.attached_to(attachment):
                session.finish_input()  # half-close
        except grpc.RpcError:
            session.stream_broke(attachment)  # resumable: detach; else end CANCELLED
        except Exception as e:  # never let a reader die silently
            log.exception("reader of session %s failed", session.id)
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL, f"internal error reading the stream: {e}")

    def _accept_frame(self, session: ServerSession, frame: pb.Frame, w: int, h: int) -> bool:
        spec = session.spec
        arrived = time.monotonic()
        session.counters.received += 1
        self.metrics.frames_received.inc()
        seq = frame.sequence_number
        if session.last_sequence is not None and seq <= session.last_sequence:
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INVALID_ARGUMENT,
                        f"sequence number {seq} is not greater than the previous one ({session.last_sequence})")
            return False
        session.last_sequence = seq
        if spec.max_frames and session.counters.received > spec.max_frames:
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.OUT_OF_RANGE,
                        f"frame {seq} exceeds the session's max_frames of {spec.max_frames}")
            return False
        try:
            checked = codec.check_frame(frame, w, h, self.cfg.max_frame_pixels)  # header only, before any decode
        except codec.FrameError as e:
            session.end(pb.END_REASON_ERROR, e.code, e.message)
            return False
        session.begin_decode()  # decoding (and waiting for a slot) is not client idleness
        try:
            image = self.decode_pool.run(lambda: self._to_model_input(checked, spec), given_up=lambda: session.ended)
        except codec.FrameError as e:
            session.end(pb.END_REASON_ERROR, e.code, e.message)
            return False
        except ValueError as e:
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq}: {e}")
            return False
        finally:
            session.end_decode()
        if image is None:  # the session ended while the frame waited for a decode slot
            return False
        if tuple(image.shape[1:]) != spec.input_hw:  # cannot happen unless preprocess changed its rule
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL,
                        f"frame {seq} became {tuple(image.shape[1:])}, expected {spec.input_hw}")
            return False
        return session.offer(PendingFrame(seq, frame.client_timestamp_us, image, arrived))

    @staticmethod
    def _to_model_input(checked: codec.CheckedFrame, spec: SessionSpec) -> torch.Tensor:
        """The costly part of a frame (runs in a decode slot): pixels -> `[3, H, W]` float32 model input."""
        return codec.to_model_input(checked.decode(), spec.resize_mode, spec.target_size)

    def _finalize(self, session: ServerSession) -> None:
        """Called once per session when its resources are free: return the reservation."""
        self.admission.release(session.id)
        self.registry.remove(session)
        info = session.end_info
        assert info is not None  # finalized sessions have ended
        event("session_end", session_id=session.id, label=session.spec.label,
              reason=wire.END_REASONS.label(info.reason), code=info.code.name, message=info.message,
              frames_received=session.counters.received, frames_processed=session.counters.processed,
              frames_dropped=session.frames_dropped,
              duration_s=round(time.monotonic() - session.started, 3))
