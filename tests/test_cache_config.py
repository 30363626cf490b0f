"""`CacheConfig` checks the types of its fields up front (a float token budget used to fail deep in a step)."""

from __future__ import annotations

import numpy as np
import pytest

from xstreamvggt_client.cache_config import CacheConfig


@pytest.mark.parametrize("field,value", [
    ("max_tokens", 64.5), ("max_tokens", 64.0), ("max_tokens", "64"), ("max_tokens", True),
    ("pool_size", 16.0), ("pool_size", None), ("kv_bits", "4"), ("kv_bits", 4.0), ("kv_bits", False),
    ("group_size", "64"), ("group_size", 64.5), ("seed", 0.5),
])
def test_integer_fields_refuse_other_types_naming_the_field_and_value(field, value):
    with pytest.raises(ValueError) as e:
        CacheConfig(**{field: value})
    assert str(e.value) == f"{field} must be an integer, got {value!r}"


@pytest.mark.parametrize("field", ["quantize_camera", "fake_quant", "value_residual", "full_precision_special"])
@pytest.mark.parametrize("value", [1, "yes", None])
def test_flag_fields_refuse_non_booleans(field, value):
    with pytest.raises(ValueError, match=rf"^{field} must be True or False, got {value!r}$"):
        CacheConfig(**{field: value})


def test_range_errors_show_the_value_as_given():
    with pytest.raises(ValueError, match=r"^kv_bits must be one of \(2, 4, 8, 16\), got 3$"):
        CacheConfig(kv_bits=3)


def test_numpy_integers_are_accepted_as_plain_ints():
    cc = CacheConfig(max_tokens=np.int64(64), pool_size=np.int32(8), kv_bits=np.int64(4), group_size=16)
    assert cc == CacheConfig(max_tokens=64, pool_size=8, kv_bits=4, group_size=16)
    assert type(cc.max_tokens) is int and type(cc.kv_bits) is int


def test_a_float_token_budget_never_reaches_a_step(model):
    from xstreamvggt.session import StreamingSession

    with pytest.raises(ValueError, match=r"max_tokens must be an integer, got 64\.5"):
        StreamingSession(model, CacheConfig(max_tokens=64.5))
