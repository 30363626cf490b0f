"""Which key groups of a packed layer to merge so that its group table fits: one fixed-shape plan.

A packed layer quantizes keys per channel over groups of at most G consecutive tokens, and its
table holds at most M groups (`sizing.max_key_groups`). Pruning shrinks groups without merging
them, so before f new groups are added the table may need `need = ng + f - M` fewer groups.

The plan, computed on the device in a fixed number of tensor ops (no loop over merges, no host
round trip), so that one update costs the same whatever number of merges it needs:

1. **Bins.** The live groups are cut into runs by next-fit from the first group: a run grows
   while its total stays <= G. Any two neighbouring runs then hold > G tokens together, so merging
   every run would leave at most 2 floor(T / (G + 1)) + 1 groups for T tokens, which is M even with
   the f new groups of G after them: enough merges always exist.
2. **Selection.** Only as many runs as needed are merged (each run of k groups removes k - 1),
   those whose tokens have been re-quantized the fewest times first (the largest generation among
   their groups), then the smaller, then the earlier.

Each merged run becomes one group of generation max + 1; its tokens are quantized again with the
run's min/max (by the storage). Every group starts with G fresh tokens and a merge of a run removes
k - 1 >= 1 groups while re-quantizing <= G tokens, so over a stream re-quantized tokens <= tokens
stored, as before.

Layout: the table is `[2, M]` int64 (size, generation) in token order, `ng` live entries first.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

_LAST = torch.iinfo(torch.long).max


@dataclass
class MergePlan:
    """What a merge does to the table. All `[M]` tensors are indexed by the OLD group index,
    but `src` and `table`, which are indexed by the NEW one.

    merged: the group belongs to a run that is merged now (its tokens are re-quantized).
    run: index of the group's run (its runs are in token order; only meaningful for live groups).
    new_id: the group's index after the merge (a merged run's groups share one).
    src: for each new entry, the old group it comes from (a merged run: its first group); past `ng`,
        the entry's own index, so that a plan that merges nothing moves nothing (skipping it is the same).
    table: `[2, M]` the new sizes and generations (0 past `ng`).
    ng: 0-d, live groups after the merge.
    top_generation: 0-d, the largest generation a merged run gets now (0: no merge).
    """

    merged: Tensor
    run: Tensor
    new_id: Tensor
    src: Tensor
    table: Tensor
    ng: Tensor
    top_generation: Tensor


def _next_fit_heads(sizes: Tensor, group_size: int) -> Tensor:
    """`[M]` bool: the groups that start a next-fit run (runs of total <= G, cut from the left).

    next(i), the first group of the run after one that starts at i, is found for every i at once
    (prefix sums and a sorted search); the heads are 0, next(0), next(next(0)), ..., the orbit of 0,
    found by pointer doubling (log2 M rounds)."""
    M = sizes.shape[0]
    dev = sizes.device
    total = torch.cumsum(sizes, 0)
    start = total - sizes
    nxt = torch.searchsorted(total, start + group_size, right=True).clamp(max=M)
    jump = torch.cat([nxt, nxt.new_full((1,), M)])  # [M + 1], M: past the end, maps to itself
    rounds = max(1, (M - 1).bit_length())
    t = torch.arange(M, device=dev)
    bit = ((t >> torch.arange(rounds, device=dev)[:, None]) & 1).bool()  # [rounds, M]: bit k of t
    pos = torch.zeros(M, dtype=torch.long, device=dev)  # pos[t] = next^t(0)
    for k in range(rounds):
        pos = torch.where(bit[k], jump.index_select(0, pos), pos)
        jump = jump.index_select(0, jump)
    heads = torch.zeros(M + 1, dtype=torch.bool, device=dev).index_fill(0, pos, True)
    return heads[:M]


def merge_plan(table: Tensor, ng: Tensor, need: Tensor, group_size: int) -> MergePlan:
    """The plan that removes at least `need` (0-d int64, may be <= 0: nothing to do) of the `ng`
    live groups of `table` `[2, M]` (size, generation), as the module docstring describes."""
    sizes, gens = table[0], table[1]
    M = sizes.shape[0]
    dev = sizes.device
    a = torch.arange(M, device=dev)
    live = a < ng
    # groups past the live ones are singletons that never merge (size G + 1)
    heads = _next_fit_heads(torch.where(live, sizes, group_size + 1), group_size)
    run = torch.cumsum(heads, 0) - 1
    members = torch.zeros(M, dtype=torch.long, device=dev).scatter_add(0, run, live.long())
    run_size = torch.zeros(M, dtype=torch.long, device=dev).scatter_add(0, run, torch.where(live, sizes, 0))
    run_gen = torch.zeros(M, dtype=torch.long, device=dev).scatter_reduce(0, run, torch.where(live, gens, 0),
                                                                         "amax")
    removes = (members - 1).clamp(min=0)
    # runs by priority (generation, size, position); runs that merge nothing go last
    key = torch.where(removes > 0, (run_gen * (group_size + 1) + run_size) * M + a, _LAST)
    order = torch.argsort(key)
    removed = removes.index_select(0, order)
    chosen = (torch.cumsum(removed, 0) - removed < need) & (removed > 0)
    take = torch.zeros(M, dtype=torch.bool, device=dev).scatter(0, order, chosen)  # per run
    merged = take.index_select(0, run) & live
    keeps_entry = live & (heads | merged.logical_not())  # a merged run keeps its first entry
    new_id = torch.cumsum(keeps_entry, 0) - 1
    ng_new = keeps_entry.sum()
    slot = torch.where(keeps_entry, new_id, M)
    src = torch.arange(M + 1, device=dev).scatter(0, slot, a)[:M]
    new_size = torch.where(merged, run_size.index_select(0, run), sizes)
    new_gen = torch.where(merged, run_gen.index_select(0, run) + 1, gens)
    new_table = torch.where(a < ng_new, torch.stack([new_size, new_gen]).index_select(1, src), 0)
    return MergePlan(merged=merged, run=run, new_id=new_id, src=src, table=new_table, ng=ng_new,
                     top_generation=torch.where(take, run_gen + 1, 0).amax())
