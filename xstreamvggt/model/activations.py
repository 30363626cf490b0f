"""Output activations of the StreamVGGT heads (named as in the official configs).

Dense heads end in a conv whose last channel is a confidence logit and whose other
channels are the prediction (`exp` for depth, `inv_log` for world points); the camera
head's 9-d pose encoding is split into translation, quaternion and field of view, each
with its own activation.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

DENSE_ACTIVATIONS = ("exp", "inv_log", "relu", "linear", "sigmoid", "norm", "norm_exp")
CONF_ACTIVATIONS = ("expp1", "expp0", "sigmoid")
POSE_ACTIVATIONS = ("linear", "relu", "exp", "inv_log")


def inverse_log(x: Tensor) -> Tensor:
    """sign(x) * (exp(|x|) - 1): undoes a signed log(1 + |y|) compression of scene coordinates."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def activate_values(x: Tensor, activation: str) -> Tensor:
    """Apply a prediction activation to `x` `[..., C]` (channels last)."""
    if activation == "exp":
        return torch.exp(x)
    if activation == "inv_log":
        return inverse_log(x)
    if activation == "relu":
        return F.relu(x)
    if activation == "linear":
        return x
    if activation == "sigmoid":
        return torch.sigmoid(x)
    if activation == "norm":
        return x / x.norm(dim=-1, keepdim=True)
    if activation == "norm_exp":
        length = x.norm(dim=-1, keepdim=True).clamp(min=1e-8)
        return (x / length) * torch.expm1(length)
    raise ValueError(f"unknown activation {activation!r}; known: {', '.join(DENSE_ACTIVATIONS)}")


def activate_confidence(x: Tensor, activation: str) -> Tensor:
    """Map a confidence logit to a confidence; `expp1` = 1 + exp(x) (always > 1)."""
    if activation == "expp1":
        return 1 + torch.exp(x)
    if activation == "expp0":
        return torch.exp(x)
    if activation == "sigmoid":
        return torch.sigmoid(x)
    raise ValueError(f"unknown confidence activation {activation!r}; known: {', '.join(CONF_ACTIVATIONS)}")


def activate_dense(out: Tensor, activation: str, conf_activation: str) -> tuple[Tensor, Tensor]:
    """Split a dense head output `[B, C, H, W]` into `(preds [B, H, W, C-1], conf [B, H, W])`."""
    channels_last = out.permute(0, 2, 3, 1)
    return (activate_values(channels_last[..., :-1], activation),
            activate_confidence(channels_last[..., -1], conf_activation))


def activate_pose(pose_enc: Tensor, trans_act: str = "linear", quat_act: str = "linear",
                  fl_act: str = "relu") -> Tensor:
    """Activate a raw pose encoding `[..., 9]`: translation (3), quaternion xyzw (4), FoV h/w (2)."""
    parts = (pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7:])
    acts = (trans_act, quat_act, fl_act)
    for act in acts:
        if act not in POSE_ACTIVATIONS:
            raise ValueError(f"unknown pose activation {act!r}; known: {', '.join(POSE_ACTIVATIONS)}")
    return torch.cat([activate_values(p, a) for p, a in zip(parts, acts, strict=True)], dim=-1)
