"""Action and state normalization from the dataset statistics (docs/reference.md "Normalization and state").

Modes (one per dataset family, chosen in the config):

* ``quantile``: per dimension, q01 -> -1 and q99 -> +1, clipped to [-1, 1] (LIBERO);
* ``minmax``: per dimension, min -> -1 and max -> +1, clipped (RoboCasa-GR1 absolute joint targets).

A dimension whose range is (numerically) zero maps to 0 and denormalizes to its low bound.
:class:`Normalizer` is an ``nn.Module`` holding its bounds as buffers and its mode as extra state, so
LightningModule checkpoints carry it and the rollout policy denormalizes actions with exactly the
statistics the model was trained with.  It accepts torch tensors and numpy arrays alike.

Shape letters as in ``vjepa_wam/core/constants.py``; ``...`` = any leading dims.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from vjepa_wam.core.io import read_json

MODES = {"quantile": ("q01", "q99"), "minmax": ("min", "max")}
_EPS = 1e-8


def _bounds(stats: dict, part: str, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    lo_key, hi_key = MODES[mode]
    if part not in stats or lo_key not in stats[part] or hi_key not in stats[part]:
        raise ValueError(f"statistics lack {part}.{lo_key} / {part}.{hi_key} needed by the {mode!r} normalization")
    return torch.tensor(stats[part][lo_key], dtype=torch.float32), torch.tensor(
        stats[part][hi_key], dtype=torch.float32
    )


class Normalizer(nn.Module):
    """Maps raw actions (..., A) and state (..., S) to [-1, 1] and back.

    Args:
        stats: the content of ``stats.json`` (``actions`` / ``state`` -> per-dimension lists).
        mode: ``quantile`` or ``minmax``.
    """

    def __init__(self, stats: dict, mode: str = "quantile") -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown normalization mode {mode!r}; expected one of {sorted(MODES)}")
        self.mode = mode
        for part in ("actions", "state"):
            lo, hi = _bounds(stats, part, mode)
            self.register_buffer(f"{part}_low", lo)
            self.register_buffer(f"{part}_high", hi)

    @classmethod
    def from_file(cls, path: str | Path, mode: str = "quantile") -> Normalizer:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: run `vjepa-wam-prep stats --root {path.parent}` first")
        return cls(read_json(path), mode)

    @classmethod
    def from_state_dict(cls, state_dict: dict) -> Normalizer:
        """Rebuild from a checkpoint's ``state_dict()`` alone (no stats file needed)."""
        mode = state_dict["_extra_state"]["mode"]
        stats = {p: dict.fromkeys(MODES[mode], state_dict[f"{p}_low"].tolist()) for p in ("actions", "state")}
        norm = cls(stats, mode)
        norm.load_state_dict(state_dict)
        return norm

    def get_extra_state(self) -> dict:
        return {"mode": self.mode}

    def set_extra_state(self, state: dict) -> None:
        if state["mode"] not in MODES:
            raise ValueError(
                f"checkpoint normalization mode {state['mode']!r} unknown; expected one of {sorted(MODES)}"
            )
        self.mode = state["mode"]

    @property
    def action_dim(self) -> int:
        return int(self.actions_low.numel())

    @property
    def state_dim(self) -> int:
        return int(self.state_low.numel())

    def _bounds_like(self, part: str, x):
        lo, hi = getattr(self, f"{part}_low"), getattr(self, f"{part}_high")
        if x.shape[-1] != lo.numel():
            raise ValueError(f"{part} has {x.shape[-1]} dims, the statistics have {lo.numel()}")
        if isinstance(x, np.ndarray):
            return lo.numpy(), hi.numpy(), np
        return lo.to(x.device, x.dtype), hi.to(x.device, x.dtype), torch

    def _normalize(self, part: str, x):
        lo, hi, xp = self._bounds_like(part, x)
        span = hi - lo
        safe = xp.where(span > _EPS, span, xp.ones_like(span))
        y = xp.where(span > _EPS, 2 * (x - lo) / safe - 1, xp.zeros_like(x))
        return y.clip(-1, 1)

    def _denormalize(self, part: str, y):
        lo, hi, _ = self._bounds_like(part, y)
        return (y.clip(-1, 1) + 1) / 2 * (hi - lo) + lo

    def normalize_actions(self, actions_A):
        return self._normalize("actions", actions_A)

    def denormalize_actions(self, actions_A):
        return self._denormalize("actions", actions_A)

    def normalize_state(self, state_S):
        return self._normalize("state", state_S)

    def denormalize_state(self, state_S):
        return self._denormalize("state", state_S)
