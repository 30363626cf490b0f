"""The key-group merge plan (`key_groups.merge_plan`) against a plain-Python statement of its rule,
and the guarantee the table capacity rests on: merging every next-fit run always makes room."""

from __future__ import annotations

import random

import pytest
import torch

from xstreamvggt.cache.key_groups import merge_plan
from xstreamvggt.cache.sizing import max_key_groups


def reference(sizes: list[int], gens: list[int], need: int, G: int) -> tuple[list[int], list[int], list[bool]]:
    """The rule in plain Python: next-fit runs, then the cheapest runs until `need` groups are gone.
    Returns the new sizes, new generations and, per old group, whether it was merged."""
    runs: list[list[int]] = []
    for i, s in enumerate(sizes):
        if runs and sum(sizes[j] for j in runs[-1]) + s <= G:
            runs[-1].append(i)
        else:
            runs.append([i])
    ranked = sorted((r for r in runs if len(r) > 1),
                    key=lambda r: (max(gens[j] for j in r), sum(sizes[j] for j in r), r[0]))
    chosen, removed = set(), 0
    for r in ranked:
        if removed >= need:
            break
        chosen.add(r[0])
        removed += len(r) - 1
    new_sizes, new_gens, merged = [], [], [False] * len(sizes)
    for r in runs:
        if r[0] in chosen:
            new_sizes.append(sum(sizes[j] for j in r))
            new_gens.append(max(gens[j] for j in r) + 1)
            for j in r:
                merged[j] = True
        else:
            new_sizes += [sizes[j] for j in r]
            new_gens += [gens[j] for j in r]
    return new_sizes, new_gens, merged


def run_plan(sizes, gens, M, need, G):
    ng = len(sizes)
    table = torch.zeros(2, M, dtype=torch.long)
    table[0, :ng], table[1, :ng] = torch.tensor(sizes, dtype=torch.long), torch.tensor(gens, dtype=torch.long)
    return merge_plan(table, torch.tensor(ng), torch.tensor(need), G)


@pytest.mark.parametrize("seed", range(40))
def test_plan_matches_the_rule(seed):
    rnd = random.Random(seed)
    G = rnd.choice([4, 8, 16, 64])
    M = rnd.randint(2, 40)
    ng = rnd.randint(1, M)
    sizes = [rnd.randint(1, G) if rnd.random() < 0.3 else rnd.randint(1, max(1, G // 3)) for _ in range(ng)]
    gens = [rnd.randint(0, 3) for _ in range(ng)]
    need = rnd.randint(-2, ng)
    plan = run_plan(sizes, gens, M, need, G)
    new_sizes, new_gens, merged = reference(sizes, gens, need, G)
    n2 = len(new_sizes)
    assert int(plan.ng) == n2
    assert plan.table[0, :n2].tolist() == new_sizes and plan.table[1, :n2].tolist() == new_gens
    assert plan.table[:, n2:].abs().sum() == 0
    assert plan.merged[:ng].tolist() == merged and not plan.merged[ng:].any()
    # every old group's new index points at the entry that now holds its tokens
    starts = [sum(new_sizes[:j]) for j in range(n2)]
    for i in range(ng):
        j = int(plan.new_id[i])
        assert starts[j] <= sum(sizes[:i]) < starts[j] + new_sizes[j]
    top = max((gens[i] for i in range(ng) if merged[i]), default=-1) + 1
    assert int(plan.top_generation) == top


def test_nothing_needed_changes_nothing():
    sizes, gens = [3, 2, 5, 1, 1], [0, 1, 0, 2, 0]
    plan = run_plan(sizes, gens, 8, 0, 8)
    assert int(plan.ng) == 5 and plan.table[0, :5].tolist() == sizes and not plan.merged.any()
    assert plan.new_id[:5].tolist() == [0, 1, 2, 3, 4] and int(plan.top_generation) == 0
    assert plan.src.tolist() == list(range(8))  # moves nothing, unused entries included: skipping it is the same


def test_cheapest_run_goes_first():
    # next-fit runs (G = 8): [2, 3] (generation 2), [7, 1] (0, 8 tokens), [1, 4] (0, 5 tokens), [6]
    sizes, gens = [2, 3, 7, 1, 1, 4, 6], [2, 0, 0, 0, 0, 0, 0]
    plan = run_plan(sizes, gens, 10, 1, 8)
    assert plan.table[0, :int(plan.ng)].tolist() == [2, 3, 7, 1, 5, 6]  # generation 0, then the smaller
    assert plan.table[1, :int(plan.ng)].tolist() == [2, 0, 0, 0, 1, 0]
    plan = run_plan(sizes, gens, 10, 2, 8)
    assert plan.table[0, :int(plan.ng)].tolist() == [2, 3, 8, 5, 6]
    plan = run_plan(sizes, gens, 10, 3, 8)  # every run needed
    assert plan.table[0, :int(plan.ng)].tolist() == [5, 8, 5, 6]
    assert plan.table[1, :int(plan.ng)].tolist() == [3, 1, 1, 0] and int(plan.top_generation) == 3


@pytest.mark.parametrize("seed", range(30))
def test_merging_every_run_always_makes_room(seed):
    """Whatever pruning left, merging as needed fits f new groups of G into M = max_key_groups(S, G)
    whenever the tokens fit the arena (the capacity argument of `sizing.max_key_groups`)."""
    rnd = random.Random(100 + seed)
    G = rnd.choice([4, 8, 16, 64])
    S = rnd.randint(G, 40 * G)
    M = max_key_groups(S, G)
    f = rnd.randint(0, S // G)
    room = S - f * G  # quantized tokens that can stay beside the new groups
    sizes: list[int] = []
    while len(sizes) < M and sum(sizes) < room:
        sizes.append(rnd.randint(1, min(G, room - sum(sizes))))
    if not sizes:
        return
    plan = run_plan(sizes, [0] * len(sizes), M, len(sizes) + f - M, G)
    assert int(plan.ng) + f <= M
    assert plan.table[0, :int(plan.ng)].sum() == sum(sizes) and plan.table[0].max() <= G
