"""What the server holds in device memory: weights + one batch workspace + one reservation per session.

- The **batch workspace** is the activation memory of one forward pass of a full batch: the worker
  runs at most `max_batch_size` frames at once, so it is needed once per batch slot, not once per
  session. Each slot is sized for one frame at the server's default input (`default_target_size`
  square, the largest input the crop and pad modes make from it) attending to the default cache's
  bound. On CUDA the server measures it at start (`torch.cuda.max_memory_allocated`, see
  `main.measure_batch_workspace`); elsewhere it is `frame_workspace_bytes` x `max_batch_size`.
- A **session reservation** is its KV-cache budget (`xstreamvggt.cache.budget.cache_budget`, the one
  source of truth the cache honours), plus its host staging buffers when the device is the host
  (decoded frames waiting for the model, results waiting for gRPC), plus the part of its frame's
  activation workspace that exceeds a batch slot (a session asking for a larger input or a longer
  cache than the default; 0 for the default configuration).

- The **CUDA-graph slots** (`--compile` on CUDA only): the compiled step replays its CUDA graphs on one
  copy of a steady session cache per batch row (`xstreamvggt.graph_slots`), so `max_batch_size` x the
  default session's cache budget at the slot size is reserved once, at start (`graph_slot_bytes`), and
  the slots never hold more (a batch that would need more runs without CUDA graphs).
- The **CUDA graphs' memory pools** (`--compile` on CUDA only): cudagraph trees record each graph into a
  private pool, which keeps the graph's activations for its replays and which no other allocation can use;
  `torch.cuda.memory_allocated` does not see them between replays. The server measures what the pools hold
  after the compile warm-up (`xstreamvggt.compile.graph_pool_bytes`) and takes it out of the sessions'
  capacity before it admits any (`graph_pool_bytes`). The batch workspace stays: the batches off the graphs
  (buckets the warm-up did not compile, caches still filling) allocate theirs in the ordinary pool.

Invariant: a batch of n frames needs at most n slots + the excess its sessions reserved, so
weights + batch workspace + graph slots + graph pools + reserved bytes bound the device memory at every
instant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from xstreamvggt.cache.config import CacheConfig
from xstreamvggt.config import ModelConfig
from xstreamvggt.images import check_target, max_target_size

from .config import ServerConfig

# Headroom over the counted tensors for allocator rounding and temporaries not counted below.
WORKSPACE_SAFETY = 1.5
# float32 arrays of one FrameResult: depth, depth_conf, world_points (3), world_points_conf.
RESULT_CHANNELS = 6
FLOAT32 = 4


@dataclass(frozen=True)
class Reservation:
    """Bytes one session holds in the capacity ledger.

    `workspace_bytes` (the wire's `Budget.workspace_bytes`) is everything besides the cache:
    `buffer_bytes` (host staging, CPU only) + `excess_workspace_bytes` (activation beyond a slot)."""

    cache_bytes: int
    buffer_bytes: int
    excess_workspace_bytes: int
    tokens_per_frame: int
    input_hw: tuple[int, int]
    cache_parts: dict[str, int] = field(default_factory=dict)

    @property
    def workspace_bytes(self) -> int:
        return self.buffer_bytes + self.excess_workspace_bytes

    @property
    def total_bytes(self) -> int:
        return self.cache_bytes + self.workspace_bytes


@dataclass(frozen=True)
class BatchWorkspace:
    """The activation workspace reserved once, at start: `batch_size` slots of `slot_bytes`.

    slot_hw: (H, W) model input a slot is sized for; slot_bytes: one frame's activation peak
    there (the estimate, or the measured batch peak / batch_size); measured: True on CUDA."""

    slot_hw: tuple[int, int]
    cached_tokens: int
    slot_bytes: int
    batch_size: int
    measured: bool = False

    @property
    def total_bytes(self) -> int:
        return self.slot_bytes * self.batch_size


def attended_tokens(cache_cfg: CacheConfig, tokens_per_frame: int, max_frames: int | None) -> int:
    """Most cached tokens a global-attention layer attends to (besides the frame's own)."""
    if cache_cfg.bounded:
        return cache_cfg.max_tokens
    if not max_frames:
        raise ValueError("the full cache policy needs max_frames to be sized")
    return max_frames * tokens_per_frame


def frame_workspace_bytes(model_cfg: ModelConfig, height: int, width: int, cached_tokens: int,
                          dtype_bytes: int) -> int:
    """Estimated peak activation bytes of one frame at `height` x `width` model input.

    Counted: the DINO and aggregator blocks' live tensors (residual, norm, qkv, attention output,
    MLP hidden), attention scores against `cached_tokens` + the frame's own tokens (float32, as
    the non-fused kernels materialise them), the aggregator outputs kept for the heads, one DPT
    head's fusion pyramid and full-resolution output convolutions, the float32 result arrays
    and their wire copies. Multiplied by WORKSPACE_SAFETY.
    """
    rows, cols = model_cfg.patch_grid(height, width)
    p = model_cfg.tokens_per_frame(height, width)
    agg, dino = model_cfg.aggregator, model_cfg.dino
    live_per_token = 4 + 3 + agg.mlp_ratio  # x, norm, attn out, proj + qkv + MLP hidden (x embed_dim)
    aggregator = p * agg.embed_dim * live_per_token * dtype_bytes
    scores = agg.num_heads * p * (p + cached_tokens) * 4
    dino_tokens = 1 + dino.num_register_tokens + rows * cols
    dino_part = dino_tokens * dino.embed_dim * (4 + 3 + dino.mlp_ratio) * dtype_bytes \
        + dino.num_heads * dino_tokens * dino_tokens * 4
    kept = agg.depth * p * 2 * agg.embed_dim * dtype_bytes
    heads = [h for h in (model_cfg.depth_head, model_cfg.point_head) if h is not None]
    dpt = 0
    for h in heads:
        pyramid = sum(c * (rows * cols) * s * s for c, s in zip(h.out_channels, (4, 2, 1, 1), strict=True))
        fusion = h.features * (8 * rows) * (8 * cols) * 3
        full_res = (h.features // 2 + 32 + h.output_dim) * height * width * 2
        dpt = max(dpt, (pyramid + fusion + full_res) * dtype_bytes)
    head_outputs = RESULT_CHANNELS * height * width * 4
    counted = aggregator + scores + dino_part + kept + dpt + head_outputs
    results = 2 * RESULT_CHANNELS * height * width * 4  # numpy result + serialized copy
    return int(counted * WORKSPACE_SAFETY) + results


def session_buffer_bytes(input_hw: tuple[int, int], pending_frames: int) -> int:
    """Host staging of one session at model input (H, W): its decoded frames `[3, H, W]` float32
    (`pending_frames` queued + 1 in the batch) and its results waiting for gRPC (at most
    `pending_frames` + 1 undelivered, RESULT_CHANNELS float32 planes each) plus the wire copy of
    the one being encoded."""
    h, w = input_hw
    frames = (pending_frames + 1) * 3 * h * w * FLOAT32
    results = (pending_frames + 2) * RESULT_CHANNELS * h * w * FLOAT32
    return frames + results


def slot_size(cfg: ServerConfig) -> tuple[int, int]:
    """(H, W) a batch slot is sized for: the default target size, square (what pad makes of it;
    crop makes no side longer)."""
    return cfg.default_target_size, cfg.default_target_size


def estimate_batch_workspace(model_cfg: ModelConfig, cfg: ServerConfig) -> BatchWorkspace:
    """The CPU estimate of the batch workspace: `max_batch_size` x one frame's workspace at the
    slot size, attending to the default cache's bound (the full policy: `max_full_frames` frames)."""
    h, w = slot_size(cfg)
    cached = attended_tokens(cfg.default_cache, model_cfg.tokens_per_frame(h, w), cfg.max_full_frames)
    slot = frame_workspace_bytes(model_cfg, h, w, cached, cfg.dtype_bytes)
    return BatchWorkspace(slot_hw=(h, w), cached_tokens=cached, slot_bytes=slot,
                          batch_size=cfg.largest_batch)


def session_reservation(model_cfg: ModelConfig, cache_cfg: CacheConfig, input_hw: tuple[int, int],
                        dtype_bytes: int, max_frames: int | None = None, *,
                        pending_frames: int = ServerConfig.max_pending_frames, host_buffers: bool = True,
                        slot: BatchWorkspace | None = None) -> Reservation:
    """The session's reservation at model input size `input_hw` = (H, W).

    `dtype_bytes` is the compute dtype's size (the cache stores 16-bit entries in it).
    `host_buffers`: count the host staging (True when the device is the host, i.e. CPU).
    `slot`: the server's batch workspace; the session reserves what its frame needs beyond one
    slot (None: nothing beyond, e.g. for a bare cache + buffers figure)."""
    from xstreamvggt.cache.budget import cache_budget

    h, w = input_hw
    tpf = model_cfg.tokens_per_frame(h, w)
    budget = cache_budget(model_cfg, cache_cfg, tpf, dtype_bytes=dtype_bytes,
                          max_frames=max_frames or None)
    excess = 0
    if slot is not None:
        need = frame_workspace_bytes(model_cfg, h, w, attended_tokens(cache_cfg, tpf, max_frames), dtype_bytes)
        estimate_at_slot = frame_workspace_bytes(model_cfg, *slot.slot_hw, slot.cached_tokens, dtype_bytes)
        excess = max(0, need - estimate_at_slot)
    buffers = session_buffer_bytes((h, w), pending_frames) if host_buffers else 0
    return Reservation(cache_bytes=int(budget.total_bytes), buffer_bytes=buffers, excess_workspace_bytes=excess,
                       tokens_per_frame=tpf, input_hw=(h, w),
                       cache_parts={k: int(v) for k, v in budget.parts.items()})


def check_default_session(model_cfg: ModelConfig, cfg: ServerConfig) -> None:
    """ValueError naming the flags where the default session (--size, and --cache with its settings) does not
    fit the model: a server that started would refuse every client that takes the defaults."""
    check_target(cfg.default_target_size, model_cfg.patch_size, max_target_size(model_cfg.img_size), name="--size")
    try:
        session_reservation(model_cfg, cfg.default_cache, slot_size(cfg), cfg.dtype_bytes, cfg.max_full_frames)
    except ValueError as e:
        raise ValueError(f"the default cache (--cache, --cache-tokens, --kv-bits, --group-size) does not fit "
                         f"this model: {e}") from None


def graph_slot_bytes(model_cfg: ModelConfig, cfg: ServerConfig) -> int:
    """Bytes the CUDA-graph slots may hold (`--compile` on CUDA): one default session's cache budget at
    the slot size per batch row."""
    one = session_reservation(model_cfg, cfg.default_cache, slot_size(cfg), cfg.dtype_bytes, host_buffers=False)
    return cfg.largest_batch * one.cache_bytes


def sessions_fit(capacity_bytes: int, weights_bytes: int, workspace: BatchWorkspace | int,
                 reservation: Reservation | int) -> int:
    """K = floor((capacity - weights - batch workspace) / session reservation), >= 0."""
    ws = workspace.total_bytes if isinstance(workspace, BatchWorkspace) else int(workspace)
    one = reservation.total_bytes if isinstance(reservation, Reservation) else int(reservation)
    if one <= 0:
        raise ValueError("a session reservation must be > 0 bytes")
    return max(0, capacity_bytes - weights_bytes - ws) // one


@dataclass(frozen=True)
class Sizer:
    """The server's one sizing rule: a session's reservation given the server's batch workspace.

    host_buffers: True when the device is the host (CPU): the staging buffers count then."""

    model_cfg: ModelConfig
    dtype_bytes: int
    pending_frames: int
    workspace: BatchWorkspace
    host_buffers: bool

    def reservation(self, cache_cfg: CacheConfig, input_hw: tuple[int, int],
                    max_frames: int | None = None) -> Reservation:
        return session_reservation(self.model_cfg, cache_cfg, input_hw, self.dtype_bytes, max_frames,
                                   pending_frames=self.pending_frames, host_buffers=self.host_buffers,
                                   slot=self.workspace)
