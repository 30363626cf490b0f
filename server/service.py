"""The gRPC service: proto I/O, request validation and status codes.

Each `Stream` call runs on a handler thread of the sync gRPC server (see docs/server.md for why
sync): it validates the `SessionOpen`, asks admission for the reservation, then starts a reader
thread (decodes and queues frames) and itself drains the session's outbox (encodes results).
The model runs only on the batching worker.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from typing import Any, Iterator

import grpc

from xstreamvggt import __version__
from xstreamvggt.cache.config import CacheConfig
from xstreamvggt.v1 import reconstruction_pb2 as pb
from xstreamvggt.v1 import reconstruction_pb2_grpc as pb_grpc

from . import codec
from .admission import AdmissionController, Cancelled, Refused
from .auth import client_identity
from .config import ServerConfig
from .logs import event
from .sessions import END_REASON_LABEL, Outcome, PendingFrame, Session, SessionRegistry, SessionSpec
from .sizing import Reservation, Sizer, session_reservation
from .status import rich_status

log = logging.getLogger("xstreamvggt.server")

POLICY_NAME = {pb.CACHE_POLICY_FULL: "full", pb.CACHE_POLICY_XSTREAM: "xstream",
               pb.CACHE_POLICY_SLIDING: "sliding", pb.CACHE_POLICY_RANDOM: "random"}
POLICY_ENUM = {v: k for k, v in POLICY_NAME.items()}
RESIZE_NAME = {pb.RESIZE_MODE_CROP: "crop", pb.RESIZE_MODE_PAD: "pad", pb.RESIZE_MODE_NONE: "none"}
ALL_OUTPUTS = (pb.OUTPUT_DEPTH, pb.OUTPUT_DEPTH_CONF, pb.OUTPUT_WORLD_POINTS, pb.OUTPUT_WORLD_POINTS_CONF,
               pb.OUTPUT_CAMERA)
MAX_LABEL = 128
_NO_OPEN_IN_TIME = object()
HALF_CLOSE_CONFIRM_S = 0.2  # SessionClose ends at once; a bare half-close is confirmed after this


class InvalidRequest(Exception):
    def __init__(self, message: str, code: grpc.StatusCode = grpc.StatusCode.INVALID_ARGUMENT) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def _enum_ok(enum_type, value: int) -> bool:
    return value in enum_type.values()


def parse_open(req: pb.SessionOpen, cfg: ServerConfig, patch_size: int, img_size: int) -> SessionSpec:
    """Validate a SessionOpen against the server's limits and fill in defaults."""
    c, d = req.cache, cfg.default_cache
    if not _enum_ok(pb.CachePolicy, c.policy):
        raise InvalidRequest(f"unknown cache policy value {c.policy}")
    policy = POLICY_NAME.get(c.policy, d.policy)
    try:
        cache = CacheConfig(policy=policy, max_tokens=c.max_tokens or d.max_tokens,
                            pool_size=c.pool_size or d.pool_size, kv_bits=c.kv_bits or d.kv_bits,
                            group_size=c.group_size or d.group_size,
                            quantize_camera=bool(c.quantize_camera or d.quantize_camera), seed=d.seed)
    except ValueError as e:
        raise InvalidRequest(f"bad cache settings: {e}") from None
    if cache.bounded and cache.max_tokens > cfg.max_cache_tokens:
        raise InvalidRequest(f"cache max_tokens {cache.max_tokens} exceeds the server's limit "
                             f"{cfg.max_cache_tokens}")
    if policy == "full":
        if not cfg.allow_full_policy:
            raise InvalidRequest("the full (unbounded) cache policy is disabled on this server")
        if not c.max_frames:
            raise InvalidRequest("the full cache policy is unbounded: set cache.max_frames to size it")
        if c.max_frames > cfg.max_full_frames:
            raise InvalidRequest(f"cache.max_frames {c.max_frames} exceeds the server's limit "
                                 f"{cfg.max_full_frames} for the full policy")
    for o in req.outputs:
        if o == pb.OUTPUT_UNSPECIFIED or not _enum_ok(pb.Output, o):
            raise InvalidRequest(f"unknown output value {o}")
    outputs = tuple(sorted(set(req.outputs))) or ALL_OUTPUTS
    if not _enum_ok(pb.Precision, req.precision):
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
    if not _enum_ok(pb.ResizeMode, req.resize_mode):
        raise InvalidRequest(f"unknown resize mode value {req.resize_mode}")
    mode = RESIZE_NAME.get(req.resize_mode, cfg.default_resize_mode)
    target = req.target_size or cfg.default_target_size
    if mode != "none":
        if target % patch_size or target > 2 * img_size:
            raise InvalidRequest(f"target_size must be a multiple of {patch_size} up to {2 * img_size}, "
                                 f"got {target}")
    elif w % patch_size or h % patch_size:
        raise InvalidRequest(f"resize mode NONE needs frames whose sides are multiples of {patch_size}, "
                             f"got {w}x{h}")
    if not _enum_ok(pb.BackpressurePolicy, req.backpressure):
        raise InvalidRequest(f"unknown backpressure policy value {req.backpressure}")
    timeout = req.admission_timeout_ms / 1000.0 if req.admission_timeout_ms else cfg.admission_timeout_s
    return SessionSpec(
        cache=cache, max_frames=int(c.max_frames), outputs=outputs, precision=precision,
        label=req.client_label, frame_hw=(h, w), input_hw=codec.model_input_size(h, w, mode, target),
        resize_mode=mode, target_size=target,
        backpressure=req.backpressure or pb.BACKPRESSURE_POLICY_WAIT,
        wait_for_admission=req.wait_for_admission,
        admission_timeout_s=min(timeout, cfg.max_admission_timeout_s))


def cache_settings_message(cache: CacheConfig, max_frames: int = 0) -> pb.CacheSettings:
    return pb.CacheSettings(policy=POLICY_ENUM[cache.policy], max_tokens=cache.max_tokens,
                            kv_bits=cache.kv_bits, pool_size=cache.pool_size, group_size=cache.group_size,
                            max_frames=max_frames, quantize_camera=cache.quantize_camera)


def _fill(tensor: pb.Tensor, array, dtype: int) -> None:
    t = codec.encode_tensor(array, dtype)
    tensor.data, tensor.dtype = t.data, t.dtype
    tensor.shape.extend(t.shape)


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
        _fill(fr.depth, r.depth, dense)
    if pb.OUTPUT_DEPTH_CONF in wanted:
        _fill(fr.depth_conf, r.depth_conf, dense)
    if pb.OUTPUT_WORLD_POINTS in wanted:
        _fill(fr.world_points, r.world_points, dense)
    if pb.OUTPUT_WORLD_POINTS_CONF in wanted:
        _fill(fr.world_points_conf, r.world_points_conf, dense)
    if pb.OUTPUT_CAMERA in wanted:
        _fill(fr.camera.pose_enc, r.pose_enc, pb.DTYPE_FLOAT32)
        _fill(fr.camera.extrinsic, r.extrinsic, pb.DTYPE_FLOAT32)
        _fill(fr.camera.intrinsic, r.intrinsic, pb.DTYPE_FLOAT32)
    return msg


class ReconstructionService(pb_grpc.ReconstructionServicer):
    """Implements `xstreamvggt.v1.Reconstruction`."""

    def __init__(self, cfg: ServerConfig, model: Any, device_name: str, admission: AdmissionController,
                 registry: SessionRegistry, metrics, wake_worker, info_extra=None, sizer: Sizer | None = None) -> None:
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
                default_cache=cache_settings_message(self.cfg.default_cache),
                max_session_bytes=self.admission.max_session_bytes,
                max_sessions_per_client=self.cfg.max_sessions_per_client))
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
    def Stream(self, request_iterator: Iterator[pb.ClientMessage], context) -> Iterator[pb.ServerMessage]:
        first = self._first_message(request_iterator)
        if first is _NO_OPEN_IN_TIME:
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                          f"no SessionOpen within {self.cfg.idle_timeout_s:g} s (idle timeout)")
        if first is None:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the stream ended before a SessionOpen")
        if isinstance(first, grpc.RpcError):
            return
        if first.WhichOneof("kind") != "open":
            context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                          f"the first message must be a SessionOpen, got {first.WhichOneof('kind') or 'nothing'}")
        try:
            spec, res = self._spec(first.open)
        except InvalidRequest as e:
            self.metrics.reject("invalid")
            event("session_refused", reason="invalid", message=e.message, label=first.open.client_label[:MAX_LABEL])
            context.abort(e.code, e.message)

        session_id = uuid.uuid4().hex[:16]
        cancelled = threading.Event()
        context.add_callback(cancelled.set)
        try:
            waited = self.admission.admit(session_id, res.total_bytes, wait=spec.wait_for_admission,
                                          timeout_s=spec.admission_timeout_s, cancelled=cancelled,
                                          identity=client_identity(context.invocation_metadata(), context.peer()))
        except Cancelled:
            return
        except Refused as r:
            self.metrics.reject(r.reason)
            event("session_refused", reason=r.reason, message=r.message, label=spec.label,
                  budget_bytes=res.total_bytes)
            code = grpc.StatusCode.UNAVAILABLE if r.reason == "draining" else grpc.StatusCode.RESOURCE_EXHAUSTED
            context.abort_with_status(rich_status(code, r.message, r.retry_after_s))

        try:
            from xstreamvggt.session import StreamingSession

            stream = StreamingSession(self.model, cache_config=spec.cache, dtype=self.cfg.dtype)
        except (ValueError, NotImplementedError) as e:
            self.admission.release(session_id)
            self.metrics.reject("invalid")
            code = grpc.StatusCode.UNIMPLEMENTED if isinstance(e, NotImplementedError) else \
                grpc.StatusCode.INVALID_ARGUMENT
            context.abort(code, f"cannot open the session: {e}")
        except Exception as e:  # out of memory despite the reservation, or a library bug
            self.admission.release(session_id)
            log.exception("opening session %s failed", session_id)
            context.abort(grpc.StatusCode.INTERNAL, f"cannot open the session: {e}")

        session = Session(session_id, spec, res, stream, self.cfg.max_pending_frames, self.metrics,
                          on_finalize=self._finalize, wake_worker=self._wake_worker)
        self.registry.add(session)
        context.add_callback(lambda: session.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED,
                                                 "the client cancelled or disconnected"))
        if cancelled.is_set():  # gone while we were opening
            session.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "the client cancelled")
            return
        event("session_start", session_id=session_id, label=spec.label, budget_bytes=res.total_bytes,
              cache_bytes=res.cache_bytes, workspace_bytes=res.workspace_bytes, policy=spec.cache.policy,
              max_tokens=spec.cache.max_tokens, kv_bits=spec.cache.kv_bits,
              input=f"{spec.input_hw[1]}x{spec.input_hw[0]}", admission_wait_s=round(waited, 4),
              peer=context.peer())

        yield pb.ServerMessage(accepted=pb.SessionAccepted(
            session_id=session_id, granted_budget_bytes=res.total_bytes, cache_budget_bytes=res.cache_bytes,
            workspace_bytes=res.workspace_bytes, cache=cache_settings_message(spec.cache, spec.max_frames),
            model=self.model_info, input_height=spec.input_hw[0], input_width=spec.input_hw[1],
            outputs=spec.outputs, precision=spec.precision, max_pending_frames=self.cfg.max_pending_frames,
            backpressure=spec.backpressure, idle_timeout_ms=int(self.cfg.idle_timeout_s * 1000),
            admission_wait_ms=int(waited * 1000)))

        reader = threading.Thread(target=self._read, args=(session, request_iterator, cancelled),
                                  name=f"xsv-reader-{session_id}", daemon=True)
        reader.start()
        encode_failed = False
        while True:
            item = session.outbox.get()
            if isinstance(item, Outcome):
                if encode_failed:  # results after a gap would break the in-order promise
                    session.delivered()
                    continue
                try:
                    msg = result_message(spec, item)
                except Exception as e:  # a bug on the way out: a clear status, and the session is freed
                    log.exception("encoding a result of session %s failed", session_id)
                    encode_failed = True
                    session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL,
                                f"cannot encode the result of frame {item.frame.sequence_number}: {e}")
                    session.delivered()
                    continue
                self.metrics.end_to_end_latency.observe(time.monotonic() - item.frame.arrived)
                yield msg  # returns once gRPC took it (flow control): then the next frame may run
                session.delivered()
                continue
            yield item
            if item.WhichOneof("kind") == "status":
                info = session.end_info
                if info.code != grpc.StatusCode.OK:
                    context.set_code(info.code)
                    context.set_details(info.message)
                return

    def _first_message(self, request_iterator):
        """The first client message; None if the stream ended, the RpcError if the call broke,
        `_NO_OPEN_IN_TIME` after `--idle-timeout` (a silent stream must not hold a handler thread,
        and with it one of gRPC's concurrent-call slots, forever)."""
        box: queue.Queue = queue.Queue(maxsize=1)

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
            return box.get(timeout=self.cfg.idle_timeout_s or None)
        except queue.Empty:
            return _NO_OPEN_IN_TIME

    def _read(self, session: Session, request_iterator, cancelled: threading.Event) -> None:
        """Reader thread: validate, decode and queue the session's frames."""
        spec = session.spec
        h, w = spec.frame_hw
        try:
            for msg in request_iterator:
                if session.ended:
                    return
                kind = msg.WhichOneof("kind")
                if kind == "frame":
                    if not self._accept_frame(session, msg.frame, w, h):
                        return
                elif kind == "close":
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
            session.finish_input()  # half-close
        except grpc.RpcError:
            session.end(pb.END_REASON_CANCELLED, grpc.StatusCode.CANCELLED, "the client cancelled or disconnected")
        except Exception as e:  # never let a reader die silently
            log.exception("reader of session %s failed", session.id)
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL, f"internal error reading the stream: {e}")

    def _accept_frame(self, session: Session, frame: pb.Frame, w: int, h: int) -> bool:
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
            rgb = codec.decode_frame(frame, w, h, self.cfg.max_frame_pixels)
            image = codec.to_model_input(rgb, spec.resize_mode, spec.target_size)
        except codec.FrameError as e:
            session.end(pb.END_REASON_ERROR, e.code, e.message)
            return False
        except ValueError as e:
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INVALID_ARGUMENT, f"frame {seq}: {e}")
            return False
        if tuple(image.shape[1:]) != spec.input_hw:  # cannot happen unless preprocess changed its rule
            session.end(pb.END_REASON_ERROR, grpc.StatusCode.INTERNAL,
                        f"frame {seq} became {tuple(image.shape[1:])}, expected {spec.input_hw}")
            return False
        return session.offer(PendingFrame(seq, frame.client_timestamp_us, image, arrived))

    def _finalize(self, session: Session) -> None:
        """Called once per session when its resources are free: return the reservation."""
        self.admission.release(session.id)
        self.registry.remove(session)
        info = session.end_info
        event("session_end", session_id=session.id, label=session.spec.label,
              reason=END_REASON_LABEL[info.reason], code=info.code.name, message=info.message,
              frames_received=session.counters.received, frames_processed=session.counters.processed,
              frames_dropped=session.frames_dropped,
              duration_s=round(time.monotonic() - session.started, 3))
