"""Multi-head attention helpers: head split / merge and the key-padding mask shaped for SDPA.

Shape letters as in ``vjepa_wam/core/constants.py``; ``h`` heads of ``d`` channels, ``X = h * d``.
"""

from __future__ import annotations

import torch


def split_heads(x_BNX: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, h*d) -> (B, h, N, d)."""
    return x_BNX.unflatten(-1, (heads, -1)).transpose(1, 2)


def merge_heads(x_BhNd: torch.Tensor) -> torch.Tensor:
    """(B, h, N, d) -> (B, N, h*d)."""
    return x_BhNd.transpose(1, 2).flatten(2)


def key_padding_bias(mask_BL: torch.Tensor | None) -> torch.Tensor | None:
    """Boolean key-padding mask (True = attend) shaped for SDPA: (B, 1, 1, L)."""
    return None if mask_BL is None else mask_BL[:, None, None, :]
