"""What the predictor and expert blocks take precomputed: condition K/V, flow-time modulations, joint K/V.

The blocks of :mod:`vjepa_wam.models.predictor` and :mod:`vjepa_wam.models.action_expert` read their
cross-attention keys / values, their adaptive-norm modulation and the expert's joint-attention keys / values
from these objects (as litgpt's KV cache or openpi's ``past_key_values``).  Training builds them inside every
forward pass; the sampler builds each once where it does not change: the text K/V once per prompt, the state
K/V and the predictor interface once per decision, the modulations once per Euler schedule.

Shape letters as in ``vjepa_wam/core/constants.py``; h heads of d channels, L condition tokens ([text; state]),
Nc context tokens.  K / V are laid out (B, h, N, d) as ``scaled_dot_product_attention`` reads them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

KV = tuple[torch.Tensor, torch.Tensor]  # (K_BhNd, V_BhNd)


@dataclass
class ConditionKV:
    """Per-layer cross-attention K/V of a condition sequence and its key mask.

    Args:
        layers: one (K, V) per block, each (B, h, L, d).
        mask_BL: True at valid keys; None when every key is valid (attention then runs unmasked).
    """

    layers: list[KV]
    mask_BL: torch.Tensor | None

    def cat(self, other: ConditionKV) -> ConditionKV:
        """This sequence followed by ``other`` (the prompt's text tokens, then the state token)."""
        layers = [(torch.cat([k, ok], 2), torch.cat([v, ov], 2)) for (k, v), (ok, ov) in zip(self.layers, other.layers)]
        if self.mask_BL is None and other.mask_BL is None:
            return ConditionKV(layers, None)
        return ConditionKV(layers, torch.cat([self._mask(), other._mask()], dim=1))

    def _mask(self) -> torch.Tensor:
        if self.mask_BL is not None:
            return self.mask_BL
        k = self.layers[0][0]
        return torch.ones(k.shape[0], k.shape[2], dtype=torch.bool, device=k.device)

    @staticmethod
    def stack(items: Sequence[ConditionKV]) -> ConditionKV:
        """One batch of several sequences (one row each or more), zero-padded to the longest; padding is masked."""
        if len(items) == 1:
            return items[0]
        length = max(item.layers[0][0].shape[2] for item in items)
        if all(item.mask_BL is None and item.layers[0][0].shape[2] == length for item in items):
            mask = None
        else:
            mask = torch.cat([F.pad(item._mask(), (0, length - item._mask().shape[1])) for item in items])

        def pad(t: torch.Tensor) -> torch.Tensor:
            return F.pad(t, (0, 0, 0, length - t.shape[2]))

        layers = [
            tuple(torch.cat([pad(item.layers[j][i]) for item in items]) for i in (0, 1))
            for j in range(len(items[0].layers))
        ]
        return ConditionKV(layers, mask)


@dataclass
class PromptKV:
    """An instruction's per-layer text K/V for the predictor and for the expert (what a prompt cache holds)."""

    predictor: ConditionKV
    expert: ConditionKV

    @staticmethod
    def stack(items: Sequence[PromptKV]) -> PromptKV:
        return PromptKV(ConditionKV.stack([p.predictor for p in items]), ConditionKV.stack([p.expert for p in items]))

    def tensors(self) -> list[torch.Tensor]:
        out = []
        for cond in (self.predictor, self.expert):
            out += [t for pair in cond.layers for t in pair] + ([] if cond.mask_BL is None else [cond.mask_BL])
        return out


@dataclass
class TimeConditioning:
    """The expert's adaptive-norm modulations at one flow time.

    Args:
        blocks: per block (B or 1, 1, 6 M): shift / scale / gate of the attention and of the MLP.
        final: (B or 1, 1, 2 M): shift / scale of the output norm.
    """

    blocks: Sequence[torch.Tensor]
    final: torch.Tensor


class JointKV:
    """One expert layer's joint-attention K/V (paper Eq. 6): the predictor's context interface (with RoPE) in
    front of the action chunk's own K/V.

    With ``chunk`` given, (B, h, Nc + K, d) buffers hold the interface once and each call writes the action K/V
    behind it in place (the Euler steps then copy nothing of the context).  Without it, or when the action K/V
    carry gradients (training, a guided sampler differentiating the velocity), the two are concatenated.
    """

    def __init__(self, k_ctx: torch.Tensor, v_ctx: torch.Tensor, chunk: int | None = None) -> None:
        self.k_ctx, self.v_ctx = k_ctx, v_ctx
        self.buffers: KV | None = None
        if chunk is not None:
            b, h, nc, d = k_ctx.shape
            k, v = k_ctx.new_empty(b, h, nc + chunk, d), v_ctx.new_empty(b, h, nc + chunk, d)
            k[:, :, :nc], v[:, :, :nc] = k_ctx, v_ctx
            self.buffers = (k, v)

    @property
    def n_context(self) -> int:
        return self.k_ctx.shape[2]

    def with_actions(self, k_a: torch.Tensor, v_a: torch.Tensor) -> KV:
        """[context; action] keys and values, (B, h, Nc + K, d) each."""
        if self.buffers is None or k_a.requires_grad or self.buffers[0].shape[2] != self.n_context + k_a.shape[2]:
            return torch.cat([self.k_ctx.to(k_a.dtype), k_a], dim=2), torch.cat([self.v_ctx.to(v_a.dtype), v_a], dim=2)
        k, v = self.buffers
        k[:, :, self.n_context :] = k_a
        v[:, :, self.n_context :] = v_a
        return k, v


@dataclass
class ActionContext:
    """What the expert's velocity reads and the Euler steps leave unchanged: one decision's cached context.

    Args:
        joint: per expert layer, the predictor interface of that layer (:class:`JointKV`).
        cond: the expert's condition K/V ([text; state]).
        future_BND: the decoded future latents when the predictor's head ran (None when skipped or context-only).
    """

    joint: list[JointKV]
    cond: ConditionKV
    future_BND: torch.Tensor | None = None
