"""2D rotary position embedding of the aggregator's frame and global attention.

Each token has a position `(row, col)` inside its own frame: patches sit at
`(row + 1, col + 1)` in raster order and the camera/register tokens at `(0, 0)`.
There is no temporal position, so cached keys keep the rotation of their own frame.

The head dimension `D` is split in two halves: the first half is rotated by the row,
the second by the column. Inside a half of size `d`, channel `i` is paired with
`i + d/2` (rotate-half convention) and frequency `j` is `base ** (-2j / d)`.
Angles are always computed in float32 (as the official code does, also in float64).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class GridPositions:
    """The positions of `patch_positions(rows, cols, num_special, ...)`, for every frame of a batch,
    described instead of listed: RoPE looks its cos/sin tables up by grid (built once per grid,
    device and dtype) instead of recomputing them on every call."""

    rows: int
    cols: int
    num_special: int

    @property
    def num_tokens(self) -> int:
        return self.num_special + self.rows * self.cols


def patch_positions(rows: int, cols: int, num_special: int, batch: int,
                    device: torch.device | str | None = None) -> Tensor:
    """Token positions of one frame for `batch` frames.

    Returns `[batch, num_special + rows * cols, 2]` int64 `(row, col)`: `num_special`
    rows of `(0, 0)` followed by `(r + 1, c + 1)` for the patches in raster order.
    """
    r = torch.arange(1, rows + 1, device=device)
    c = torch.arange(1, cols + 1, device=device)
    grid = torch.stack(torch.meshgrid(r, c, indexing="ij"), dim=-1).reshape(rows * cols, 2)
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    return torch.cat([special, grid], dim=0).unsqueeze(0).expand(batch, -1, -1)


def _rotate_half(x: Tensor) -> Tensor:
    a, b = x.chunk(2, dim=-1)
    return torch.cat([-b, a], dim=-1)


class RotaryPositionEmbedding2D(nn.Module):
    """Applies 2D RoPE to queries or keys. Holds no parameters (nothing in the state_dict)."""

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)
        # (rows, cols, num_special, D, device, dtype) -> (cos, signed sin, swap), see `_grid_tables`
        self._tables: dict[tuple, tuple[Tensor, Tensor, Tensor]] = {}

    def _cos_sin(self, coord: Tensor, dim: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """cos/sin `[B, 1, N, dim]` for integer coordinates `coord` `[B, N]`."""
        exponents = torch.arange(0, dim, 2, device=coord.device, dtype=torch.float32) / dim
        inv_freq = 1.0 / (self.base ** exponents)
        angles = coord.to(torch.float32)[..., None] * inv_freq  # float32 by design
        angles = torch.cat([angles, angles], dim=-1).to(dtype)
        return angles.cos()[:, None], angles.sin()[:, None]

    def _grid_tables(self, grid: GridPositions, head_dim: int, device: torch.device,
                     dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
        """Both axes folded into one rotation over the whole head: `x * cos + x[..., swap] * sin`
        with cos, sin `[1, 1, N, D]` and `swap` `[D]` exchanging the two quarters of each half; the
        rotate-half sign lives in `sin` (negation is exact, so this is bit-identical to rotating
        each half on its own)."""
        key = (grid.rows, grid.cols, grid.num_special, head_dim, str(device), dtype)
        tables = self._tables.get(key)
        if tables is None:
            half, quarter = head_dim // 2, head_dim // 4
            pos = patch_positions(grid.rows, grid.cols, grid.num_special, 1, device=device)
            (cos_r, sin_r), (cos_c, sin_c) = (self._cos_sin(pos[..., a], half, dtype) for a in (0, 1))
            sign = torch.ones(half, device=device, dtype=dtype)
            sign[:quarter] = -1
            cos = torch.cat([cos_r, cos_c], dim=-1)
            sin = torch.cat([sin_r * sign, sin_c * sign], dim=-1)
            q = torch.arange(quarter, device=device)
            swap = torch.cat([q + quarter, q, q + 3 * quarter, q + half])
            tables = (cos, sin, swap)
            self._tables[key] = tables
        return tables

    def prepare(self, grid: GridPositions, head_dim: int, device: torch.device, dtype: torch.dtype) -> None:
        """Build the tables of `grid` now (outside a compiled step: a step that filled the table cache
        itself would be recompiled on its next call, whose guard then finds the entry)."""
        work = torch.float64 if dtype == torch.float64 else torch.float32
        self._grid_tables(grid, head_dim, torch.device(device), work)

    def forward(self, x: Tensor, pos: Tensor | GridPositions) -> Tensor:
        """Rotate `x` `[B, heads, N, D]` by positions `pos` `[B, N, 2]` (row, col), or by the
        positions of a `GridPositions` (the same for every batch element; tables cached).

        The rotation runs in float32 (float64 for float64 input) and the result is
        returned in `x.dtype`, so bf16/fp16 inputs keep accurate angles.
        """
        if x.shape[-1] % 4:
            raise ValueError(f"2D RoPE needs head_dim divisible by 4, got {x.shape[-1]}")
        work = torch.float64 if x.dtype == torch.float64 else torch.float32
        half = x.shape[-1] // 2
        xw = x if x.dtype == work else x.to(work)
        if isinstance(pos, GridPositions):
            cos, sin, swap = self._grid_tables(pos, x.shape[-1], x.device, work)
            out = xw * cos + xw.index_select(-1, swap) * sin
        else:
            tables = (self._cos_sin(pos[..., 0], half, work), self._cos_sin(pos[..., 1], half, work))
            parts = []
            for (cos, sin), xa in zip(tables, xw.split(half, dim=-1), strict=True):
                parts.append(xa * cos + _rotate_half(xa) * sin)
            out = torch.cat(parts, dim=-1)
        return out if out.dtype == x.dtype else out.to(x.dtype)
