"""StreamVGGT: the aggregator plus its heads, run one frame per stream at a time.

Submodule names (`aggregator`, `camera_head`, `point_head`, `depth_head`, `track_head`) and
their registration order follow the official state_dict, so checkpoints load unchanged.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..cache.base import StreamCache
from ..config import ModelConfig
from .aggregator import Aggregator

HALF_DTYPES = (torch.float16, torch.bfloat16)


@dataclass
class StepOutput:
    """Outputs of one streaming step for B streams (one frame each), float32.

    depth `[B, H, W, 1]`, depth_conf `[B, H, W]`, world_points `[B, H, W, 3]` (first camera's
    frame, the model's normalised scale), world_points_conf `[B, H, W]`, pose_enc `[B, 9]`
    (last refinement step), pose_enc_iters `[B, iters, 9]`; with `return_tokens`:
    agg_tokens `[B, L, P, 2C]` and dino_patch_tokens `[B, patches, C]`.
    """

    depth: Tensor | None
    depth_conf: Tensor | None
    world_points: Tensor | None
    world_points_conf: Tensor | None
    pose_enc: Tensor | None
    pose_enc_iters: Tensor | None
    agg_tokens: Tensor | None = None
    dino_patch_tokens: Tensor | None = None


class StreamVGGT(nn.Module):
    """Causal streaming VGGT. Heads set to `None` in the config are not built."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.aggregator = Aggregator(cfg)
        self.camera_head = None
        self.point_head = None
        self.depth_head = None
        self.track_head = None
        if cfg.camera_head is not None:
            from .camera_head import CameraHead

            self.camera_head = CameraHead(cfg.camera_head)
        if cfg.point_head is not None or cfg.depth_head is not None:
            from .dpt_head import DPTHead

            if cfg.point_head is not None:
                self.point_head = DPTHead(cfg.point_head)
            if cfg.depth_head is not None:
                self.depth_head = DPTHead(cfg.depth_head)
        if cfg.track_head is not None:
            from .track_head import TrackHead

            self.track_head = TrackHead(cfg.track_head)

    @property
    def device(self) -> torch.device:
        return self.aggregator.camera_token.device

    @torch.no_grad()
    def step(self, images: Tensor, caches: Sequence[StreamCache], return_tokens: bool = False,
             dtype: torch.dtype = torch.float32) -> StepOutput:
        """Process one new frame for each of B streams.

        images: `[B, 3, H, W]` float RGB in [0, 1], H and W multiples of 14.
        caches: B `StreamCache` (element b reads and extends `caches[b]`; its `frames_seen`
            picks the frame-0 token variant and is incremented here).
        dtype: float32, or bfloat16/float16 = autocast for the aggregator only (the heads
            always run in float32, as the official inference does). Half precision is meant for
            CUDA; on CPU it works (autocast) but is slow, so sessions refuse it there.
        """
        return stream_step(self.forward_frame, images, caches, return_tokens, dtype)

    @torch.no_grad()
    def forward_frame(self, images: Tensor, caches: Sequence[StreamCache], first_frame: Sequence[bool],
                      return_tokens: bool = False, dtype: torch.dtype = torch.float32) -> StepOutput:
        """The device work of `step` (what `xstreamvggt.compile` compiles): the caches' tensors change, their
        host counters do not (`stream_step` advances them). `first_frame[b]`: stream b is at its first frame."""
        if len(caches) != images.shape[0]:
            raise ValueError(f"got {len(caches)} stream caches for a batch of {images.shape[0]} frames")
        if dtype not in HALF_DTYPES and dtype != torch.float32:
            raise ValueError(f"unsupported dtype {dtype}; use float32, bfloat16 or float16")
        images = images.to(self.device, torch.float32)
        height, width = images.shape[-2:]

        with _autocast(images.device, dtype):
            tokens, patch_start, dino_patches = self.aggregator.forward_step(images, caches, return_patch_tokens=True,
                                                                             first_frame=first_frame)
        tokens = [t.float() for t in tokens]

        pose_iters = None
        if self.camera_head is not None:
            iters = self.camera_head.forward_step(tokens[-1], caches)
            pose_iters = torch.stack([p.float() for p in iters], dim=1)
        depth = depth_conf = points = points_conf = None
        if self.depth_head is not None:
            depth, depth_conf = self.depth_head(tokens, (height, width), patch_start)
        if self.point_head is not None:
            points, points_conf = self.point_head(tokens, (height, width), patch_start)

        out = StepOutput(
            depth=depth, depth_conf=depth_conf, world_points=points, world_points_conf=points_conf,
            pose_enc=None if pose_iters is None else pose_iters[:, -1], pose_enc_iters=pose_iters,
        )
        if return_tokens:
            out.agg_tokens = torch.stack(tokens, dim=1)
            out.dino_patch_tokens = dino_patches.float()
        return out


def stream_step(forward: Callable[..., StepOutput], images: Tensor, caches: Sequence[StreamCache],
                return_tokens: bool, dtype: torch.dtype) -> StepOutput:
    """One streaming step through `forward` (`StreamVGGT.forward_frame`, or its compiled graph): the
    frame-0 flags read before it, the caches' host counters advanced after it (`StreamCache.end_frame`),
    so that a compiled `forward` reads no count that changes every frame."""
    first_frame = tuple(c.at_first_frame for c in caches)
    out = forward(images, caches, first_frame, return_tokens=return_tokens, dtype=dtype)
    for c in caches:
        c.end_frame()
    return out


def _autocast(device: torch.device, dtype: torch.dtype):
    if dtype in HALF_DTYPES:
        return torch.autocast(device_type=device.type, dtype=dtype)
    return contextlib.nullcontext()


@contextlib.contextmanager
def _parameters_on_meta() -> Iterator[None]:
    """Create every parameter on the meta device (no memory, no init cost) while buffers stay
    real: a model built this way is completed by `load_state_dict(..., assign=True)`."""
    register = nn.Module.register_parameter

    def register_on_meta(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        if param is not None and param.device.type != "meta":
            param = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)
        register(module, name, param)

    nn.Module.register_parameter = register_on_meta  # type: ignore[method-assign,assignment]
    try:
        yield
    finally:
        nn.Module.register_parameter = register  # type: ignore[method-assign]


def build_model(cfg: ModelConfig, device: str | torch.device = "cpu", meta: bool | str = False) -> StreamVGGT:
    """Build a StreamVGGT in eval mode.

    meta=False: real, randomly initialised tensors on `device`.
    meta=True: everything on the meta device (shapes only; e.g. to check a manifest).
    meta="params": parameters on meta, buffers real; fill with `weights.apply_state_dict`.
    """
    if meta is True:
        with torch.device("meta"):
            return StreamVGGT(cfg).eval()
    if meta == "params":
        with _parameters_on_meta():
            return StreamVGGT(cfg).eval()
    if meta is not False:
        raise ValueError(f"meta must be True, False or 'params', got {meta!r}")
    with torch.device(device):  # initialise where the model will run (no CPU copy of a 5 GB model)
        return StreamVGGT(cfg).eval()
