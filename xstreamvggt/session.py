"""Streaming sessions: the caches of one stream and `step(frame) -> FrameResult`.

`StreamingSession` is the library's unit of work (the server holds one per gRPC stream);
`step_sessions` runs one frame of several sessions as one batched forward. Neither is
thread-safe: one caller (e.g. the server's device worker) drives a session at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .cache import FULL, CacheConfig, StreamCache, build_stream_cache
from .compile import CompiledStep, batch_step, compile_step
from .geometry import pose_encoding_to_camera
from .precision import dtype_name, model_dtype, parse_dtype

__all__ = ["FrameResult", "StreamingSession", "step_sessions", "parse_dtype", "compile_step", "CompiledStep"]


@dataclass
class FrameResult:
    """Outputs for one frame of one stream (numpy float32 unless noted).

    depth `[H, W]` and world_points `[H, W, 3]` are in the model's normalised scale unit, the
    points in the first camera's frame (OpenCV axes); depth_conf / world_points_conf `[H, W]`
    (>= 1); pose_enc `[9]` (t, quaternion xyzw, fov_h, fov_w); extrinsic `[3, 4]`
    camera-from-world; intrinsic `[3, 3]` in model-input pixels; frame_index (0-based);
    cache lengths per global layer / camera-trunk block after this frame; cache_bytes of the
    session after this frame. pose_enc_iters `[iters, 9]`; agg_tokens `[L, P, 2C]` and
    dino_patch_tokens `[patches, C]` only when asked for.
    """

    depth: np.ndarray
    depth_conf: np.ndarray
    world_points: np.ndarray
    world_points_conf: np.ndarray
    pose_enc: np.ndarray
    extrinsic: np.ndarray
    intrinsic: np.ndarray
    frame_index: int
    cache_len_global: list[int]
    cache_len_camera: list[int]
    cache_bytes: int
    pose_enc_iters: np.ndarray | None = None
    agg_tokens: np.ndarray | None = None
    dino_patch_tokens: np.ndarray | None = None


class StreamingSession:
    """One stream: its KV caches, its frame size, its frame counter.

    model: a `StreamVGGT` (eval mode). cache_config: how the caches are bounded and stored.
    device: where the caches live (default: the model's device). dtype: the compute dtype,
    which is the dtype the model's weights were loaded in (`load_model(..., dtype=...)` or
    `precision.cast_model`): None takes it from the model, another value is refused.
    compile: run this model's steps through `compile_step(model)` (torch.compile, one graph
    per batch size and frame size; shared by every session of the model).
    """

    def __init__(self, model: Any, cache_config: CacheConfig = FULL, device: str | torch.device | None = None,
                 dtype: str | torch.dtype | None = None, compile: bool = False) -> None:
        if not isinstance(cache_config, CacheConfig):
            raise TypeError(f"cache_config must be a CacheConfig, got {type(cache_config).__name__}")
        self.model = model
        self.cache_config = cache_config
        self.device = _session_device(device, model.device)
        if model.camera_head is None or model.depth_head is None or model.point_head is None:
            raise ValueError("a streaming session needs a model with camera, depth and point heads")
        weights = model_dtype(model)
        self.dtype = weights if dtype is None else parse_dtype(dtype)
        if self.dtype != weights:
            raise ValueError(f"dtype {dtype_name(self.dtype)} differs from the model's weights "
                             f"({dtype_name(weights)}): load the model in that dtype "
                             f"(load_model(..., dtype='{dtype_name(self.dtype)}') or --dtype)")
        if compile:
            compile_step(model)
        self.cache: StreamCache | None = build_stream_cache(model.cfg, cache_config, self.device, self.dtype)
        self.frame_size: tuple[int, int] | None = None
        # set when a forward pass failed half-way: some layers hold the frame, others do not
        self.failed: str | None = None

    # ---- state
    @property
    def closed(self) -> bool:
        return self.cache is None

    @property
    def frames_seen(self) -> int:
        return self._live_cache().frames_seen

    def _live_cache(self) -> StreamCache:
        if self.cache is None:
            raise RuntimeError("session is closed")
        return self.cache

    def reset(self) -> None:
        """Start a new stream (empty caches; the next frame is frame 0 and may have a new size)."""
        self._live_cache().reset()
        self.frame_size = None
        self.failed = None

    def snapshot(self) -> bytes:
        """The whole state of this session as bytes (see `xstreamvggt.snapshot`)."""
        from .snapshot import snapshot

        return snapshot(self)

    @classmethod
    def restore(cls, model: Any, data: bytes, cache_config: CacheConfig | None = None,
                device: str | torch.device | None = None) -> StreamingSession:
        """A session on `model` that continues the one `data` was taken from, bit-identically."""
        from .snapshot import restore

        return restore(model, data, cache_config, device)

    def close(self) -> None:
        """Free the caches; any later `step` raises. Closing twice is fine."""
        if self.cache is not None:
            self.cache.reset()
        self.cache = None

    def cache_lengths(self) -> dict[str, list[int]]:
        """Tokens held per layer: {'global': [L ints], 'camera': [trunk_depth ints]}."""
        c = self._live_cache()
        return {"global": c.global_lengths(), "camera": c.camera_lengths()}

    def cache_bytes(self) -> int:
        """Bytes of all cache tensors of this session (0 after close)."""
        return 0 if self.cache is None else self.cache.nbytes()

    # ---- stepping
    def step(self, frame: Any, return_tokens: bool = False) -> FrameResult:
        """Run one frame `[3, H, W]` float RGB in [0, 1] (torch or numpy) through the model."""
        return step_sessions(self.model, [self], [frame], return_tokens=return_tokens)[0]

    def _accept(self, frame: Any) -> torch.Tensor:
        """Validate one frame against this session; returns `[3, H, W]` float32 on the device."""
        self._live_cache()
        if self.failed is not None:
            raise RuntimeError(f"an earlier step of this session failed ({self.failed}); its caches are "
                               f"inconsistent: reset() it to start a new stream, or close() it")
        t = _frame_tensor(frame)
        size = (int(t.shape[1]), int(t.shape[2]))
        patch = self.model.cfg.patch_size
        if size[0] % patch or size[1] % patch or 0 in size:
            raise ValueError(f"frame size {size[0]}x{size[1]} is not a positive multiple of {patch}; "
                             f"use xstreamvggt.preprocess.preprocess_image first")
        if self.frame_size is not None and size != self.frame_size:
            raise ValueError(f"frame {self.frames_seen} (0-based) is {size[0]}x{size[1]} but this session's frames are "
                             f"{self.frame_size[0]}x{self.frame_size[1]} (all frames of a session share one size)")
        return t.to(self.device)


def _session_device(device: str | torch.device | None, model_device: torch.device) -> torch.device:
    """The device a session's caches live on: the model's (a bare 'cuda' means the model's GPU)."""
    if device is None:
        return model_device
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"bad session device {device!r}: {e}") from None
    if dev.type == model_device.type and dev.index is None:
        dev = model_device
    if dev != model_device:
        raise ValueError(f"session device {dev} differs from the model's device {model_device}")
    return dev


def _frame_tensor(frame: Any) -> torch.Tensor:
    """A frame -> `[3, H, W]` float32 (same device); ValueError naming what is wrong with it."""
    if isinstance(frame, torch.Tensor):
        t = frame
    else:
        arr = np.asarray(frame)
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise ValueError(f"a frame must be a [3, H, W] float array or tensor, got {type(frame).__name__}"
                             + (f" of {arr.dtype}" if isinstance(frame, np.ndarray) else ""))
        t = torch.from_numpy(arr if arr.flags.writeable else arr.copy())  # e.g. a PIL image's read-only buffer
    if t.ndim != 3 or t.shape[0] != 3:
        hint = (": an [H, W, 3] image, make it model input first (xstreamvggt.preprocess.preprocess_image)"
                if t.ndim == 3 and t.shape[-1] == 3 else "")
        raise ValueError(f"a frame must be [3, H, W] RGB, got shape {list(t.shape)}{hint}")
    if t.numel() == 0:
        raise ValueError(f"empty frame ({t.shape[1]}x{t.shape[2]})")
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    elif not t.is_floating_point():
        raise ValueError(f"a frame must be float in [0, 1] (or uint8), got {t.dtype}")
    t = t.float()
    if not torch.isfinite(t).all():
        raise ValueError("frame contains NaN or infinite values")
    lo, hi = float(t.min()), float(t.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"frame values must lie in [0, 1], got [{lo:.3g}, {hi:.3g}] "
                         f"(divide 8-bit pixels by 255, or pass uint8)")
    return t


def step_sessions(model: Any, sessions: Sequence[StreamingSession], frames: Sequence[Any],
                  return_tokens: bool = False) -> list[FrameResult]:
    """One batched forward: frame i goes to session i. All frames must share one size, all
    sessions the model and dtype; each session's own size rule still holds. Sessions whose
    frame is invalid raise before anything runs (no session advances)."""
    if len(sessions) != len(frames):
        raise ValueError(f"{len(sessions)} sessions but {len(frames)} frames")
    if not sessions:
        return []
    if len({id(s) for s in sessions}) != len(sessions):
        raise ValueError("a session appears twice in one batch")
    for s in sessions:
        if s.model is not model:
            raise ValueError("all sessions of a batch must belong to the given model")
    dtypes = {s.dtype for s in sessions}
    if len(dtypes) != 1:
        raise ValueError(f"sessions of one batch must share a dtype, got {sorted(map(str, dtypes))}")
    tensors = []
    for i, (s, f) in enumerate(zip(sessions, frames, strict=True)):
        try:
            tensors.append(s._accept(f))
        except ValueError as e:  # which of the batch's sessions: the message alone says "this session"
            raise ValueError(f"sessions[{i}]: {e}") from None
    sizes = {tuple(t.shape[1:]) for t in tensors}
    if len(sizes) != 1:
        raise ValueError(f"frames of one batch must share one size, got {sorted(sizes)}")
    height, width = sizes.pop()

    caches = [s._live_cache() for s in sessions]
    indices = [c.frames_seen for c in caches]
    run = model.step if return_tokens else batch_step(model)
    try:
        out = run(torch.stack(tensors), caches, return_tokens=return_tokens, dtype=sessions[0].dtype)
    except BaseException as e:  # incl. KeyboardInterrupt: the caches may hold part of this frame
        for s in sessions:
            s.failed = f"{type(e).__name__}: {e}".splitlines()[0][:200]
        raise
    pose = out.pose_enc.double().cpu()
    extrinsic, intrinsic = pose_encoding_to_camera(pose, (height, width))

    def np32(x: torch.Tensor | None, b: int) -> np.ndarray | None:
        return None if x is None else x[b].detach().float().cpu().numpy()

    def head(x: torch.Tensor | None, b: int, name: str) -> np.ndarray:
        if x is None:  # a FrameResult needs every head; ModelConfig builds them all for sessions
            raise RuntimeError(f"the model has no {name} output")
        return x[b].detach().float().cpu().numpy()

    results = []
    for b, s in enumerate(sessions):
        s.frame_size = (height, width)
        c = caches[b]
        results.append(FrameResult(
            depth=head(out.depth, b, "depth")[..., 0],
            depth_conf=head(out.depth_conf, b, "depth_conf"),
            world_points=head(out.world_points, b, "world_points"),
            world_points_conf=head(out.world_points_conf, b, "world_points_conf"),
            pose_enc=head(out.pose_enc, b, "pose_enc"),
            extrinsic=extrinsic[b].float().numpy(),
            intrinsic=intrinsic[b].float().numpy(),
            frame_index=indices[b],
            cache_len_global=c.global_lengths(),
            cache_len_camera=c.camera_lengths(),
            cache_bytes=c.nbytes(),
            pose_enc_iters=np32(out.pose_enc_iters, b),
            agg_tokens=np32(out.agg_tokens, b),
            dino_patch_tokens=np32(out.dino_patch_tokens, b),
        ))
    return results
