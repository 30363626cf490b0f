"""Quantizer and bit packing: the official simulation bit for bit, packing round trips,
the real quantizer's error bound and float16 scale handling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xstreamvggt.cache import quant


@pytest.fixture(scope="module")
def pq(tiny_dir):
    return np.load(tiny_dir / "outputs_prune_quant.npz")


@pytest.mark.parametrize("frame", [1, 3])
def test_official_fake_quant_bit_exact(pq, frame):
    for name, per_channel in (("k", True), ("v", False)):
        x = torch.from_numpy(pq[f"quant_f{frame}_l0_{name}_in"])
        want = pq[f"quant_f{frame}_l0_{name}_out"]
        got = quant.fake_quantize_official(x, 4, 64, per_channel=per_channel).numpy()
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)  # bit for bit


def test_official_fake_quant_pads_keys_with_zeros():
    # 3 tokens of one channel, all positive: the zero padding drags the group's min to 0
    x = torch.tensor([[[2.0], [2.5], [3.0]]])
    y = quant.fake_quantize_official(x, 4, 64, per_channel=True)
    scale = 3.0 / 15
    assert torch.allclose(y, torch.round(x / scale) * scale)


@pytest.mark.parametrize("bits", [2, 4, 8])
def test_pack_unpack_round_trip(bits):
    g = torch.Generator().manual_seed(bits)
    codes = torch.randint(0, 1 << bits, (3, 7, 64), generator=g).to(torch.uint8)
    packed = quant.pack(codes, bits)
    assert packed.dtype == torch.uint8 and packed.shape == (3, 7, 64 * bits // 8)
    assert torch.equal(quant.unpack(packed, bits), codes)


def test_pack_layout_low_bits_first():
    codes = torch.tensor([[1, 2, 3, 4]], dtype=torch.uint8)
    assert quant.pack(codes, 4).tolist() == [[0x21, 0x43]]
    assert quant.pack(codes, 2).tolist() == [[1 | 2 << 2 | 3 << 4 | 0 << 6]]


def test_pack_rejects_partial_bytes():
    with pytest.raises(ValueError):
        quant.pack(torch.zeros(1, 3, dtype=torch.uint8), 4)


@pytest.mark.parametrize("bits", [2, 4, 8])
def test_quantize_error_within_half_step_when_range_holds_zero(bits):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 64, 32, generator=g)  # every channel's range straddles 0 here
    codes, scale, zero = quant.quantize(x, bits, dim=1)
    assert codes.dtype == torch.uint8 and scale.dtype == torch.float16 and zero.dtype == torch.float16
    assert scale.shape == (2, 1, 32) and int(codes.max()) <= (1 << bits) - 1
    y = quant.dequantize(codes, scale, zero, torch.float32)
    # half a step, plus the zero-point rounding (another half step at most at the ends)
    assert bool(((y - x).abs() <= scale.float() + 1e-6).all())
    inner = (x > x.amin(1, keepdim=True)) & (x < x.amax(1, keepdim=True))
    assert float((y - x).abs()[inner].max()) > 0


def test_quantize_scale_rounded_up_to_fp16():
    x = torch.tensor([[0.0, 1.0 / 3.0, 0.7, 1.2345678]])
    _, scale, _ = quant.quantize(x, 4, dim=1)
    assert float(scale) >= 1.2345678 / 15  # the range still fits the codes


def test_next_up_is_the_next_float16_for_every_positive_normal_one():
    """The scale's round-up in arithmetic equals the next bit pattern for all 30,720 positive normal
    float16 values (65504 goes to inf, as the bit pattern does)."""
    pattern = torch.arange(0x0400, 0x7C00, dtype=torch.int32).to(torch.int16)
    got = quant.next_up(pattern.view(torch.float16))
    assert torch.equal(got.view(torch.int16), pattern + 1)


def test_quantize_runs_under_vmap_as_one_by_one():
    """The vmapped cache pass quantizes (cache/batching.py): vmap must not meet an op it has no rule for
    (torch 2.11 has none for `view(dtype)`), and the result is the per-row one."""
    x = torch.randn(4, 3, 8, 16, generator=torch.Generator().manual_seed(0))
    batched = torch.func.vmap(lambda t: quant.quantize(t, 4, dim=-1))(x)
    for b in range(4):
        for got, want in zip(batched, quant.quantize(x[b], 4, dim=-1), strict=True):
            assert torch.equal(got[b], want)


def test_quantize_constant_group_keeps_a_normal_scale():
    x = torch.zeros(1, 64, 4)
    codes, scale, zero = quant.quantize(x, 4, dim=1)
    assert float(scale.min()) > 0  # no float16 underflow to 0
    assert torch.equal(quant.dequantize(codes, scale, zero, torch.float32), x)


def test_same_formula_as_official_for_full_groups(pq):
    # with a float16-exact scale the real quantizer lands on the official grid
    x = torch.from_numpy(pq["quant_f1_l0_v_in"])
    codes, scale, zero = quant.quantize(x, 4, dim=-1)
    y = quant.dequantize(codes, scale, zero, torch.float32)
    ref = quant.fake_quantize_official(x, 4, 64, per_channel=False)
    step = scale.float()
    assert bool(((y - ref).abs() <= step + 1e-6).all())
    assert float((y - ref).abs().mean()) < 0.05 * float(step.mean())
