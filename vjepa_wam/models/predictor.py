"""Instruction-conditioned future-latent predictor (paper Sec. 3.1, docs/reference.md "Predictor").

Context latents are projected to the predictor width; one learned future query (zero init) is
repeated at every target position; learned view embeddings are added to both.  Each pre-norm block
applies bidirectional self-attention with 3D RoPE over [context; queries], cross-attention to the
condition sequence [text tokens; state token], and a GELU MLP.  The output is LN -> future positions
-> Linear back to the encoder width.

The layer-wise context interface (paper Sec. 3.2) is, at every layer j, the self-attention keys (with
RoPE) and values at the context positions, computed from the normalized block input and not
detached.  With ``future_queries=False`` (paper Table 9, context-only) the sequence is the context alone
and no future latents are predicted.

Shape letters as in ``vjepa_wam/core/constants.py``; Nc / Nf: context / future tokens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from vjepa_wam.models.cache import KV, ConditionKV
from vjepa_wam.models.layers import ConditionProjection, CrossAttention, init_weights
from vjepa_wam.nn.attention import merge_heads, split_heads
from vjepa_wam.nn.rope import apply_rope, grid_coords, rope_tables, view_index
from vjepa_wam.core.settings import FLAG, POSITIVE_INT, Range, Setting

Interface = list[tuple[torch.Tensor, torch.Tensor]]  # per layer: (K_BhNcd with RoPE, V_BhNcd)


@dataclass
class TokenGeometry:
    """Latent token layout shared by the encoder, the data and the predictor.

    Args:
        views: camera views, encoded independently.
        grid: (rows, columns) of latent tokens per view and tubelet.
        context_tubelets: observed tubelets (1 in the paper: frames t-4 and t).
        future_tubelets: predicted tubelets (4 in the paper).
    """

    views: int = 2
    grid: tuple[int, int] = (14, 14)
    context_tubelets: int = 1
    future_tubelets: int = 4

    @property
    def tokens_per_tubelet(self) -> int:
        return self.views * self.grid[0] * self.grid[1]

    @property
    def context_tokens(self) -> int:
        return self.context_tubelets * self.tokens_per_tubelet

    @property
    def future_tokens(self) -> int:
        return self.future_tubelets * self.tokens_per_tubelet


@dataclass
class PredictorConfig:
    """Future predictor hyper-parameters (paper Table 7; docs/reference.md "Predictor").

    Args:
        depth: transformer blocks; must equal the action expert's depth.
        dim: hidden width.
        heads: self-attention heads (the expert's joint attention uses the same heads and head dim).
        head_dim: channels per head.
        mlp_ratio: GELU MLP expansion.
        cond_heads: condition cross-attention heads (head dim ``head_dim``).
        future_queries: False gives the context-only control of paper Table 9.
        canonical_grid: rows/columns are rescaled to this grid for RoPE.
        qkv_bias: biases on the attention projections.
        grad_checkpointing: recompute each block in the backward pass (activation checkpointing).
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "depth": POSITIVE_INT, "dim": POSITIVE_INT, "heads": POSITIVE_INT, "head_dim": POSITIVE_INT,
        "mlp_ratio": Range(lo=0, lo_open=True), "cond_heads": POSITIVE_INT, "future_queries": FLAG,
        "canonical_grid": POSITIVE_INT, "qkv_bias": FLAG, "grad_checkpointing": FLAG,
    }

    depth: int = 24
    dim: int = 1024
    heads: int = 16
    head_dim: int = 64
    mlp_ratio: float = 4.0
    cond_heads: int = 16
    future_queries: bool = True
    canonical_grid: int = 16
    qkv_bias: bool = True
    grad_checkpointing: bool = False


class PredictorOutput(NamedTuple):
    future_BND: torch.Tensor | None  # predicted future latents (encoder width); None when context-only
    interface: Interface


class PredictorBlock(nn.Module):
    """Pre-norm block: RoPE self-attention -> condition cross-attention -> GELU MLP."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        inner = cfg.heads * cfg.head_dim
        self.heads = cfg.heads
        self.norm1 = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.qkv = nn.Linear(cfg.dim, 3 * inner, bias=cfg.qkv_bias)
        self.proj = nn.Linear(inner, cfg.dim)
        self.norm2 = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.cross = CrossAttention(cfg.dim, cfg.cond_heads, cfg.head_dim, cfg.qkv_bias)
        self.norm3 = nn.LayerNorm(cfg.dim, eps=1e-6)
        hidden = int(cfg.dim * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(cfg.dim, hidden), nn.GELU(), nn.Linear(hidden, cfg.dim))

    def forward(
        self,
        x_BNM: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor],
        n_context: int,
        cond_kv: KV,
        cond_mask_BL: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns the updated tokens and the interface (K with RoPE, V) at the context positions.

        ``cond_kv`` is this block's condition K/V (:meth:`CrossAttention.keys_values`).
        """
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(self.norm1(x_BNM)).chunk(3, dim=-1))
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        x_BNM = x_BNM + self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))
        x_BNM = x_BNM + self.cross(self.norm2(x_BNM), cond_kv, cond_mask_BL)
        x_BNM = x_BNM + self.mlp(self.norm3(x_BNM))
        return x_BNM, k[:, :, :n_context], v[:, :, :n_context]

    def context_kv(self, x_ctx_BNM: torch.Tensor, rope_ctx: tuple[torch.Tensor, torch.Tensor]) -> KV:
        """The interface alone (K with RoPE, V of the context tokens), as :meth:`forward` returns it: all that the
        expert reads of the last block when the future latents are not decoded."""
        inner = self.proj.in_features
        bias = None if self.qkv.bias is None else self.qkv.bias[inner:]
        k, v = F.linear(self.norm1(x_ctx_BNM), self.qkv.weight[inner:], bias).chunk(2, dim=-1)
        return apply_rope(split_heads(k, self.heads), *rope_ctx), split_heads(v, self.heads)


class FuturePredictor(nn.Module):
    """Predicts future latents from context latents, instruction and state; exposes the interface."""

    def __init__(
        self, enc_dim: int, text_dim: int, state_dim: int, geometry: TokenGeometry, cfg: PredictorConfig
    ) -> None:
        super().__init__()
        self.cfg, self.geometry = cfg, geometry
        g = geometry
        self.context_proj = nn.Linear(enc_dim, cfg.dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.view_embed = nn.Parameter(torch.zeros(g.views, cfg.dim))
        self.condition = ConditionProjection(text_dim, state_dim, cfg.dim)
        self.blocks = nn.ModuleList(PredictorBlock(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim, eps=1e-6)
        self.out_proj = nn.Linear(cfg.dim, enc_dim)

        ctx = range(g.context_tubelets)
        fut = range(g.context_tubelets, g.context_tubelets + g.future_tubelets)
        tubelets = list(ctx) + (list(fut) if cfg.future_queries else [])
        self._tubelets = tubelets
        self.register_buffer("views_N", view_index(len(tubelets), g.views, g.grid), persistent=False)
        self._set_rope_buffers(self.views_N.device)
        self.reset_parameters()

    def _set_rope_buffers(self, device: torch.device) -> None:
        """Token coordinates and RoPE tables, always fp32 (a bf16 cast would round the angles)."""
        g, cfg = self.geometry, self.cfg
        coords = grid_coords(self._tubelets, g.views, g.grid, cfg.canonical_grid).to(device)
        cos, sin = rope_tables(coords, cfg.head_dim)
        self.register_buffer("coords_N3", coords, persistent=False)
        self.register_buffer("rope_cos", cos, persistent=False)
        self.register_buffer("rope_sin", sin, persistent=False)

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)
        self._set_rope_buffers(self.views_N.device)  # .to(dtype) must not cast the RoPE tables
        return self

    def reset_parameters(self) -> None:
        init_weights(self)
        nn.init.trunc_normal_(self.view_embed, std=0.02)
        nn.init.zeros_(self.mask_token)
        # block outputs scaled by 1/sqrt(3 layer) (docs/reference.md "Predictor")
        for layer, block in enumerate(self.blocks, start=1):
            for proj in (block.proj, block.cross.proj, block.mlp[2]):
                proj.weight.data.div_(math.sqrt(3.0 * layer))

    @property
    def n_context(self) -> int:
        return self.geometry.context_tokens

    def embed_tokens(self, context_BND: torch.Tensor) -> torch.Tensor:
        """[projected context; future queries] + view embeddings: (B, Nc (+ Nf), M)."""
        if context_BND.shape[1] != self.n_context:
            raise ValueError(
                f"context latents have {context_BND.shape[1]} tokens, the predictor expects {self.n_context} "
                f"({self.geometry})"
            )
        x = self.context_proj(context_BND)
        if self.cfg.future_queries:
            queries = self.mask_token.expand(x.shape[0], self.geometry.future_tokens, -1)
            x = torch.cat([x, queries.to(x.dtype)], dim=1)
        return x + self.view_embed[self.views_N].to(x.dtype)

    def prompt_kv(self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None) -> ConditionKV:
        """Per-layer text K/V of an instruction (cacheable per prompt); ``text_mask_BL`` None: all tokens valid."""
        return self.condition.prompt_kv([b.cross for b in self.blocks], text_BLE, text_mask_BL)

    def condition_kv(self, prompt: ConditionKV, state_BS: torch.Tensor) -> ConditionKV:
        """Per-layer [text; state] K/V of one decision."""
        return self.condition.condition_kv([b.cross for b in self.blocks], prompt, state_BS)

    def run(self, context_BND: torch.Tensor, cond: ConditionKV, decode_future: bool = True) -> PredictorOutput:
        """The predictor pass over precomputed condition K/V.

        ``decode_future=False`` stops at the last block's interface (:meth:`PredictorBlock.context_kv`): its
        attention output, cross-attention and MLP, the final norm and the future head feed only the decoded
        future latents, which are then None.
        """
        x = self.embed_tokens(context_BND)
        interface: Interface = []
        rope, nc = (self.rope_cos, self.rope_sin), self.n_context
        full = self.blocks if decode_future else self.blocks[:-1]
        for block, kv in zip(full, cond.layers):
            if self.cfg.grad_checkpointing and self.training:
                x, k, v = checkpoint(block, x, rope, nc, kv, cond.mask_BL, use_reentrant=False)
            else:
                x, k, v = block(x, rope, nc, kv, cond.mask_BL)
            interface.append((k, v))
        if not decode_future:
            interface.append(self.blocks[-1].context_kv(x[:, :nc], (self.rope_cos[:nc], self.rope_sin[:nc])))
            return PredictorOutput(None, interface)
        future = self.out_proj(self.norm(x[:, nc:])) if self.cfg.future_queries else None
        return PredictorOutput(future, interface)

    def forward(
        self, context_BND: torch.Tensor, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor, state_BS: torch.Tensor
    ) -> PredictorOutput:
        return self.run(context_BND, self.condition_kv(self.prompt_kv(text_BLE, text_mask_BL), state_BS))
