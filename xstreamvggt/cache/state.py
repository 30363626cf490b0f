"""The state of a cache object as a plain dict (`state_dict` / `load_state_dict`, as torch modules
do), so a whole stream can be snapshotted and restored (`xstreamvggt.snapshot`).

Each stateful class names the attributes that make up its state in `STATE`: tensors (saved on
the host, restored onto the object's device), ints and None. Scratch that is rebuilt on the next
step (windows in flight, cached constants) is not state. When a class gains or renames a state
attribute, its `STATE` follows and `xstreamvggt.snapshot.FORMAT_VERSION` goes up.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch


class Stateful:
    """Mixin: `state_dict()` / `load_state_dict()` over the attributes in `STATE`."""

    STATE: ClassVar[tuple[str, ...]] = ()

    def state_dict(self) -> dict[str, Any]:
        return {name: to_host(getattr(self, name)) for name in self.STATE}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_keys(type(self).__name__, state, self.STATE)
        device = getattr(self, "device", None)
        for name in self.STATE:
            setattr(self, name, to_device(state[name], device))


def to_host(value: Any) -> Any:
    """A tensor detached on the CPU (a copy on other devices); other values unchanged."""
    return value.detach().cpu() if isinstance(value, torch.Tensor) else value


def to_device(value: Any, device: torch.device | None) -> Any:
    """A private copy of a saved tensor on `device` (so a restored stream shares nothing with the data)."""
    if isinstance(value, torch.Tensor):
        return value.to(device=device if device is not None else value.device, copy=True)
    return value


def check_keys(owner: str, state: dict[str, Any], expected: tuple[str, ...] | set[str]) -> None:
    missing, extra = set(expected) - set(state), set(state) - set(expected)
    if missing or extra:
        raise ValueError(f"{owner} state does not match this version: missing {sorted(missing)}, "
                         f"unexpected {sorted(extra)}")
