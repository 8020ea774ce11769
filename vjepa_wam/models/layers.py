"""Building blocks shared by the predictor and the action expert.

Shape letters as in ``vjepa_wam/core/constants.py``; ``x_BNM`` is a token sequence of model width M,
``cond_BLM`` the projected condition sequence ([text tokens; one state token]).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.models.cache import KV, ConditionKV
from vjepa_wam.nn.attention import key_padding_bias, merge_heads, split_heads


class CrossAttention(nn.Module):
    """Multi-head cross-attention of tokens to a condition sequence with a key-padding mask.

    The condition's keys / values come precomputed (:meth:`keys_values`, once per condition sequence: the
    sampler reuses them over every Euler step, a prompt cache over every decision).
    """

    def __init__(self, dim: int, heads: int, head_dim: int, qkv_bias: bool = True) -> None:
        super().__init__()
        self.heads = heads
        inner = heads * head_dim
        self.q = nn.Linear(dim, inner, bias=qkv_bias)
        self.kv = nn.Linear(dim, 2 * inner, bias=qkv_bias)
        self.proj = nn.Linear(inner, dim)

    def keys_values(self, cond_BLM: torch.Tensor) -> KV:
        """(K, V) of a condition sequence, (B, h, L, d) each."""
        k, v = self.kv(cond_BLM).chunk(2, dim=-1)
        return split_heads(k, self.heads), split_heads(v, self.heads)

    def forward(self, x_BNM: torch.Tensor, kv: KV, cond_mask_BL: torch.Tensor | None) -> torch.Tensor:
        q = split_heads(self.q(x_BNM), self.heads)
        out = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=key_padding_bias(cond_mask_BL))
        return self.proj(merge_heads(out))


class ConditionProjection(nn.Module):
    """Condition sequence [Linear(LN(text tokens)); Linear(LN(state))] as per-layer cross-attention K/V.

    Each module (predictor, expert) owns one, projecting into its own width (paper appendix B).  The text part
    depends on the instruction only (:meth:`prompt_kv`, cacheable per prompt), the state token on the decision.
    """

    def __init__(self, text_dim: int, state_dim: int, dim: int) -> None:
        super().__init__()
        self.text = nn.Sequential(nn.LayerNorm(text_dim, eps=1e-6), nn.Linear(text_dim, dim))
        self.state = nn.Sequential(nn.LayerNorm(state_dim, eps=1e-6), nn.Linear(state_dim, dim))

    def prompt_kv(
        self, crosses: Sequence[CrossAttention], text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None
    ) -> ConditionKV:
        """Text-token K/V of every cross-attention in ``crosses``; ``text_mask_BL`` True at valid tokens (None: all)."""
        tokens = self.text(text_BLE)
        mask = None if text_mask_BL is None else text_mask_BL.bool()
        return ConditionKV([c.keys_values(tokens) for c in crosses], mask)

    def condition_kv(
        self, crosses: Sequence[CrossAttention], prompt: ConditionKV, state_BS: torch.Tensor
    ) -> ConditionKV:
        """[text; state] K/V: the prompt's, followed by the state token's."""
        token = self.state(state_BS)[:, None]
        return prompt.cat(ConditionKV([c.keys_values(token) for c in crosses], None))


def init_weights(module: nn.Module, std: float = 0.02) -> None:
    """Truncated-normal linear weights, zero biases, unit LayerNorm (V-JEPA predictor init)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm) and m.elementwise_affine:
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
