"""What every pretraining objective provides, and the pieces several of them share (EMA, trainable encoders).

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import abc
import copy
from typing import Any

import torch
from torch import nn

from vjepa_wam.encoders.base import FrozenEncoder
from vjepa_wam.encoders.registry import build_encoder, encoder_entry


def trainable_encoder(name: str) -> FrozenEncoder:
    """The registry's seeded random ``name`` (the random twin's exact weights), with gradients on."""
    return build_encoder(name).requires_grad_(True)


def ema_copy(module: nn.Module) -> nn.Module:
    """A gradient-free copy that :func:`ema_update` moves towards ``module``."""
    return copy.deepcopy(module).requires_grad_(False)


@torch.no_grad()
def ema_update(target: nn.Module, source: nn.Module, momentum: float) -> None:
    """target <- momentum * target + (1 - momentum) * source, parameter by parameter."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s.detach(), 1.0 - momentum)


def momentum_at(schedule: tuple[float, float], progress: float) -> float:
    """Linear EMA momentum from ``schedule[0]`` to ``schedule[1]`` over training (``progress`` in [0, 1])."""
    start, end = schedule
    return start + (end - start) * min(max(progress, 0.0), 1.0)


class PretrainObjective(nn.Module, abc.ABC):
    """One family's pretraining recipe for one registry encoder.

    Args:
        encoder: registry name of the (tiny) encoder trained.
    """

    def __init__(self, encoder: str) -> None:
        super().__init__()
        self.encoder_name = encoder
        self.contract = encoder_entry(encoder).contract

    @abc.abstractmethod
    def loss(self, batch: dict[str, Any], progress: float) -> dict[str, torch.Tensor]:
        """Losses of one batch (``{"loss": total, ...terms}``); ``progress`` is the training fraction done."""

    def after_step(self, progress: float) -> None:
        """Called after each optimizer step (EMA teachers move here)."""

    @abc.abstractmethod
    def export(self) -> FrozenEncoder:
        """The trained encoder as the registry builds it (frozen; its state dict is what ships)."""
