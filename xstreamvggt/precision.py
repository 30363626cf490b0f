"""Weight precision of a StreamVGGT: which parameters are stored in bfloat16/float16 and which stay float32.

The official inference runs the aggregator under autocast and the heads with autocast disabled.
Under autocast only the matrix products (linear layers, convolutions, attention) run in the half
dtype; LayerNorm (CUDA policy), LayerScale products, the learned tokens and the positional table
stay float32 (a float32 operand promotes the elementwise op). So the half-precision model stores:

- in the half dtype: the weights and biases of every `nn.Linear` and `nn.Conv2d` of the aggregator
  (DINOv2 patch embedding and blocks, frame and global blocks), which is 99.7% of its parameters;
- in float32: the aggregator's LayerNorms, LayerScale gammas, camera/register tokens, the DINO cls
  and register tokens and positional table, and every parameter of the camera, depth, point and
  track heads (they run in float32, as the official heads do).

Autocast still runs around the aggregator (so each op uses the official precision), but its casts of
weights are no-ops: nothing is cast per frame. Converting at load time gives the same numbers as
autocast with float32 weights, since autocast rounds each weight to the half dtype the same way.
"""

from __future__ import annotations

import torch
from torch import nn

DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32, "fp32": torch.float32,
    "bfloat16": torch.bfloat16, "bf16": torch.bfloat16,
    "float16": torch.float16, "fp16": torch.float16, "half": torch.float16,
}
HALF_DTYPES = (torch.bfloat16, torch.float16)
# Module types whose parameters are matrix-product weights (run in the half dtype under autocast).
_MATMUL_MODULES = (nn.Linear, nn.Conv2d)


def parse_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """'float32' | 'bfloat16' | 'float16' (also 'fp32', 'bf16', 'fp16', 'half', or a torch dtype) -> torch dtype."""
    if isinstance(dtype, torch.dtype):
        if dtype in DTYPES.values():
            return dtype
    elif str(dtype).lower() in DTYPES:
        return DTYPES[str(dtype).lower()]
    raise ValueError(f"unsupported dtype {dtype!r}; choose float32, bfloat16 or float16")


def dtype_name(dtype: torch.dtype) -> str:
    """torch.bfloat16 -> 'bfloat16'."""
    return str(dtype).removeprefix("torch.")


def half_precision_parameters(model: nn.Module) -> list[str]:
    """Names (state_dict keys) of the parameters a half-precision model stores in the half dtype."""
    aggregator = getattr(model, "aggregator", None)
    if aggregator is None:
        raise ValueError("expected a StreamVGGT (a module with an `aggregator`)")
    names: list[str] = []
    for mod_name, module in aggregator.named_modules():
        if isinstance(module, _MATMUL_MODULES):
            prefix = f"aggregator.{mod_name}." if mod_name else "aggregator."
            names.extend(prefix + p for p, _ in module.named_parameters(recurse=False))
    return names


def cast_model(model: nn.Module, dtype: str | torch.dtype) -> nn.Module:
    """Store `model`'s weights for inference in `dtype` (in place; returns the model).

    float32 puts every parameter back in float32 (values already rounded stay rounded);
    bfloat16/float16 converts the aggregator's linear/conv weights only (see the module docstring).
    """
    target = parse_dtype(dtype)
    half = set(half_precision_parameters(model))
    for name, param in model.named_parameters():
        want = target if name in half else torch.float32
        if param.dtype != want:
            param.data = param.data.to(want)
    return model


def model_dtype(model: nn.Module) -> torch.dtype:
    """The compute dtype a model's weights are stored for: float32, bfloat16 or float16."""
    aggregator = getattr(model, "aggregator", None)
    if aggregator is None:
        raise ValueError("expected a StreamVGGT (a module with an `aggregator`)")
    dtypes = {p.dtype for m in aggregator.modules() if isinstance(m, _MATMUL_MODULES)
              for p in m.parameters(recurse=False)}
    if len(dtypes) != 1:
        raise ValueError(f"the aggregator's weights mix dtypes {sorted(map(str, dtypes))}; use cast_model()")
    return dtypes.pop()


def weight_bytes(model: nn.Module) -> dict[torch.dtype, int]:
    """Bytes of the model's parameters per storage dtype (from the tensors themselves)."""
    out: dict[torch.dtype, int] = {}
    for p in model.parameters():
        out[p.dtype] = out.get(p.dtype, 0) + p.numel() * p.element_size()
    return out
