"""Asymmetric min/max quantization (KIVI style) and bit packing.

One formula everywhere (reference README item 22), for b bits and a group reduced along
`dim`:

    scale = max((max - min) / (2^b - 1), eps)
    zero  = clamp(round(-min / scale), 0, 2^b - 1)
    code  = clamp(round(x / scale) + zero, 0, 2^b - 1)
    x_hat = scale * (code - zero)

`torch.round` rounds half to even, as the official code does. The real storage keeps
`scale` and `zero` in float16 (the scale rounded *up* to the next float16 so that the
group's range still fits the codes) and the codes bit-packed into uint8;
`fake_quantize_official` is the test-only float32 simulation of the official code.

One deliberate difference in the real storage: the official code clamps `zero` to
[0, 2^b - 1] (so it would fit a code), which makes every group whose range does not contain
0 saturate (with min = 2, max = 3 every value decodes to 1.0; 1-2% of the 64-token key
channel groups of the reference model, and most tiny groups). Stored as float16, the zero
point needs no such clamp, so `quantize` clamps it only to +-2048 (the integers float16
holds exactly); `clamp_zero=True` gives the official behaviour.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Smallest positive normal float16: a scale below it would flush to zero once stored.
_FP16_MIN_SCALE = 2.0 ** -14


_ZERO_LIMIT = 2048.0


def _as(x: Tensor, dtype: torch.dtype) -> Tensor:
    """`x` in `dtype` (no op when it already is: the streaming step counts its dispatches)."""
    return x if x.dtype == dtype else x.to(dtype)


def quantize(x: Tensor, bits: int, dim: int, clamp_zero: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Quantize `x` with one (scale, zero) per slice reduced along `dim`.

    Returns `codes` (uint8, same shape as `x`, values in [0, 2^b - 1]) and `scale`, `zero`
    (float16, `x`'s shape with `dim` kept as size 1). Computed in float32. clamp_zero: clamp
    the zero point to [0, 2^b - 1] like the official code (default: to +-2048, see above).
    """
    xf = _as(x, torch.float32)
    scale16, zero16 = scale_zero(xf.amin(dim=dim, keepdim=True), xf.amax(dim=dim, keepdim=True), bits, clamp_zero)
    return encode(xf, scale16, zero16, bits), scale16, zero16


def scale_zero(lo: Tensor, hi: Tensor, bits: int, clamp_zero: bool = False) -> tuple[Tensor, Tensor]:
    """The (scale, zero) pair, float16, of groups whose float32 minimum is `lo` and maximum `hi`
    (any matching shapes): the formula above, the scale rounded up to a float16."""
    levels = (1 << bits) - 1
    scale = ((hi - lo) / levels).clamp_min(_FP16_MIN_SCALE)
    scale16 = scale.half()
    # round up to the next representable float16 where the cast rounded down
    held = scale16.float()
    scale16 = torch.where(held < scale, next_up(held), scale16)
    zero = torch.round(-lo / scale16.float())
    zero = zero.clamp(0, levels) if clamp_zero else zero.clamp(-_ZERO_LIMIT, _ZERO_LIMIT)
    return scale16, zero.half()


def next_up(x: Tensor) -> Tensor:
    """The next float16 above each positive normal float16 value of `x` (float16, or float32 holding such
    values; 65504: inf), as the next bit pattern would be, but in arithmetic: vmap has no rule for
    reinterpreting bits (`view(dtype)`) in every torch version (2.11: none), and the vmapped cache pass
    quantizes. x (1 + 3 * 2^-12) lies 0.75 to 1.5 float16 steps above x (the step at x is x's exponent's
    2^-10), computed exactly enough in float32, so the cast rounds it to the next step (also across a
    power of two, where the step doubles)."""
    return (x.float() * (1.0 + 3.0 * 2.0 ** -12)).half()


def encode(x: Tensor, scale: Tensor, zero: Tensor, bits: int) -> Tensor:
    """Codes (uint8) of float `x` under float16 `scale`, `zero` (broadcasting):
    `clamp(round(x / scale) + zero, 0, 2^b - 1)`, computed in float32."""
    levels = (1 << bits) - 1
    return (torch.round(_as(x, torch.float32) / scale) + zero).clamp(0, levels).to(torch.uint8)


def dequantize(codes: Tensor, scale: Tensor, zero: Tensor, dtype: torch.dtype) -> Tensor:
    """`scale * (codes - zero)` in float32, cast to `dtype` (broadcasting scale/zero)."""
    # float16 scale/zero meet float32 codes: type promotion computes in float32, as explicit casts would
    return _as((_as(codes, torch.float32) - zero) * scale, dtype)


def pack(codes: Tensor, bits: int) -> Tensor:
    """Pack uint8 codes along the last axis: 8 / bits codes per byte, the first in the low bits.

    `[..., D]` -> `[..., D * bits / 8]` uint8; D * bits must be a multiple of 8.
    """
    if bits == 8:
        return _as(codes, torch.uint8)
    per = 8 // bits
    d = codes.shape[-1]
    if d % per:
        raise ValueError(f"cannot pack {d} codes of {bits} bits into whole bytes")
    c = _as(codes, torch.uint8).reshape(*codes.shape[:-1], d // per, per)
    out = c[..., 0]
    for i in range(1, per):
        out = out | (c[..., i] << (bits * i))
    return out


def unpack(packed: Tensor, bits: int) -> Tensor:
    """Inverse of `pack`: `[..., B]` uint8 -> `[..., B * 8 / bits]` uint8 codes."""
    if bits == 8:
        return packed
    per = 8 // bits
    mask = (1 << bits) - 1
    # the lowest code needs no shift and the highest no mask
    parts = [packed & mask] + [(packed >> s) & mask for s in range(bits, 8 - bits, bits)] + [packed >> (8 - bits)]
    return torch.stack(parts, dim=-1).reshape(*packed.shape[:-1], packed.shape[-1] * per)


def fake_quantize_official(x: Tensor, bits: int = 4, group_size: int = 64, per_channel: bool = True) -> Tensor:
    """Test-only: the official code's quantize-then-dequantize simulation, in float32.

    `x` `[..., T, D]`. per_channel=True (keys): groups of `group_size` tokens per channel,
    the token axis zero-padded to a multiple of `group_size` (the zeros join the last
    group's min/max) and groups counted from row 0. per_channel=False (values): groups of
    `group_size` channels per token. Scale floor 1e-12, float32 scale/zero (nothing stored).
    """
    levels = (1 << bits) - 1
    xf = x.float()
    if per_channel:
        t = xf.shape[-2]
        pad = (-t) % group_size
        if pad:
            xf = torch.cat([xf, xf.new_zeros(*xf.shape[:-2], pad, xf.shape[-1])], dim=-2)
        g = xf.reshape(*xf.shape[:-2], xf.shape[-2] // group_size, group_size, xf.shape[-1])
        red = -2
    else:
        d = xf.shape[-1]
        if d % group_size:
            raise ValueError(f"head_dim {d} is not a multiple of the group size {group_size}")
        g = xf.reshape(*xf.shape[:-1], d // group_size, group_size)
        red = -1
    lo = g.amin(dim=red, keepdim=True)
    hi = g.amax(dim=red, keepdim=True)
    scale = ((hi - lo) / levels).clamp_min(1e-12)
    zero = torch.round(-lo / scale).clamp(0, levels)
    q = (torch.round(g / scale) + zero).clamp(0, levels)
    out = scale * (q - zero)
    if per_channel:
        out = out.reshape(*out.shape[:-3], -1, out.shape[-1])[..., :t, :]
    else:
        out = out.reshape(*out.shape[:-2], -1)
    return out.to(x.dtype)
