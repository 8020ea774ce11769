"""Building blocks shared by the predictor and the action expert.

Shape letters as in ``vjepa_wam/constants.py``; ``x_BNM`` is a token sequence of model width M,
``cond_BLM`` the projected condition sequence ([text tokens; one state token]).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.nn.attention import key_padding_bias, merge_heads, split_heads


class CrossAttention(nn.Module):
    """Multi-head cross-attention of tokens to a condition sequence with a key-padding mask."""

    def __init__(self, dim: int, heads: int, head_dim: int, qkv_bias: bool = True) -> None:
        super().__init__()
        self.heads = heads
        inner = heads * head_dim
        self.q = nn.Linear(dim, inner, bias=qkv_bias)
        self.kv = nn.Linear(dim, 2 * inner, bias=qkv_bias)
        self.proj = nn.Linear(inner, dim)

    def forward(self, x_BNM: torch.Tensor, cond_BLM: torch.Tensor, cond_mask_BL: torch.Tensor | None) -> torch.Tensor:
        q = split_heads(self.q(x_BNM), self.heads)
        k, v = (split_heads(t, self.heads) for t in self.kv(cond_BLM).chunk(2, dim=-1))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=key_padding_bias(cond_mask_BL))
        return self.proj(merge_heads(out))


class ConditionProjection(nn.Module):
    """Condition sequence [Linear(LN(text tokens)); Linear(LN(state))] and its key-padding mask.

    Each module (predictor, expert) owns one, projecting into its own width (paper appendix B).
    """

    def __init__(self, text_dim: int, state_dim: int, dim: int) -> None:
        super().__init__()
        self.text = nn.Sequential(nn.LayerNorm(text_dim, eps=1e-6), nn.Linear(text_dim, dim))
        self.state = nn.Sequential(nn.LayerNorm(state_dim, eps=1e-6), nn.Linear(state_dim, dim))

    def forward(
        self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor, state_BS: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cond = torch.cat([self.text(text_BLE), self.state(state_BS)[:, None]], dim=1)
        state_valid = torch.ones_like(text_mask_BL[:, :1], dtype=torch.bool)
        return cond, torch.cat([text_mask_BL.bool(), state_valid], dim=1)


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
