"""Flow-matching action expert (paper Sec. 3.2, REFERENCE "Action expert").

DiT blocks of width M_a with adaptive RMSNorm on the flow time (scale, shift, gate from a
zero-initialized Linear), SwiGLU MLP, learned chunk-position embeddings.  At layer j the action
queries attend jointly to [context K_j (RoPE); action K] and [context V_j; action V] (paper Eq. 8),
where (K_j, V_j) is the predictor's context interface of the same layer; predictor tokens never attend
to action tokens.  A separate condition cross-attention (RMSNorm, zero-init output) reads
[text tokens; state token].

Shape letters as in ``vjepa_wam/constants.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.models.layers import ConditionProjection, CrossAttention, init_weights
from vjepa_wam.nn.attention import merge_heads, split_heads
from vjepa_wam.models.predictor import Interface


@dataclass
class ActionExpertConfig:
    """Action expert hyper-parameters (paper Table 5; REFERENCE "Action expert").

    Args:
        depth: DiT blocks; must equal the predictor depth (layer j reads predictor layer j).
        dim: hidden width.
        heads: joint-attention heads; must equal the predictor's heads.
        head_dim: joint-attention head dim; must equal the predictor's head dim.
        cond_heads: condition cross-attention heads (head dim ``head_dim``).
        mlp_hidden: SwiGLU hidden width.
        time_embed_dim: sinusoidal flow-time features before the time MLP.
    """

    depth: int = 24
    dim: int = 512
    heads: int = 16
    head_dim: int = 64
    cond_heads: int = 8
    mlp_hidden: int = 2048
    time_embed_dim: int = 256


def timestep_embedding(tau_B: torch.Tensor, dim: int, scale: float = 1000.0) -> torch.Tensor:
    """Sinusoidal embedding of the flow time scaled by 1000: (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau_B.device, dtype=torch.float32) / half)
    args = (tau_B.float() * scale)[:, None] * freqs[None]
    return torch.cat([args.cos(), args.sin()], dim=-1)


def rms_norm(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    return F.rms_norm(x, (x.shape[-1],), eps=eps)


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.gate_up = nn.Linear(dim, 2 * hidden)
        self.down = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.down(F.silu(gate) * up)


class ExpertBlock(nn.Module):
    """AdaRMSNorm -> joint attention over [context; actions] -> condition cross-attention -> AdaRMSNorm -> SwiGLU."""

    def __init__(self, cfg: ActionExpertConfig) -> None:
        super().__init__()
        inner = cfg.heads * cfg.head_dim
        self.heads = cfg.heads
        self.modulation = nn.Linear(cfg.dim, 6 * cfg.dim)  # shift/scale/gate for attention and MLP
        self.qkv = nn.Linear(cfg.dim, 3 * inner)
        self.proj = nn.Linear(inner, cfg.dim)
        self.cond_norm = nn.RMSNorm(cfg.dim, eps=1e-6)
        self.cross = CrossAttention(cfg.dim, cfg.cond_heads, cfg.head_dim)
        self.mlp = SwiGLU(cfg.dim, cfg.mlp_hidden)

    def forward(
        self,
        x_BKM: torch.Tensor,
        time_BM: torch.Tensor,
        ctx_k: torch.Tensor,
        ctx_v: torch.Tensor,
        cond_BLM: torch.Tensor,
        cond_mask_BL: torch.Tensor,
    ) -> torch.Tensor:
        mod = self.modulation(F.silu(time_BM))[:, None].chunk(6, dim=-1)
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = mod
        h = rms_norm(x_BKM) * (1 + scale_a) + shift_a
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(h).chunk(3, dim=-1))
        k = torch.cat([ctx_k.to(k.dtype), k], dim=2)  # Eq. 8: [R3D(K_c); K_a]
        v = torch.cat([ctx_v.to(v.dtype), v], dim=2)
        x_BKM = x_BKM + gate_a * self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))
        x_BKM = x_BKM + self.cross(self.cond_norm(x_BKM), cond_BLM, cond_mask_BL)
        h = rms_norm(x_BKM) * (1 + scale_m) + shift_m
        return x_BKM + gate_m * self.mlp(h)


class ActionExpert(nn.Module):
    """Velocity field v(a_tau, tau; interface, text, state) over an action chunk."""

    def __init__(self, action_dim: int, chunk: int, text_dim: int, state_dim: int, cfg: ActionExpertConfig) -> None:
        super().__init__()
        self.cfg, self.action_dim, self.chunk = cfg, action_dim, chunk
        self.action_in = nn.Linear(2 * action_dim, cfg.dim)  # [noisy chunk; per-dim valid mask]
        self.pos_embed = nn.Parameter(torch.zeros(1, chunk, cfg.dim))
        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_embed_dim, cfg.dim), nn.SiLU(), nn.Linear(cfg.dim, cfg.dim))
        self.condition = ConditionProjection(text_dim, state_dim, cfg.dim)
        self.blocks = nn.ModuleList(ExpertBlock(cfg) for _ in range(cfg.depth))
        self.final_modulation = nn.Linear(cfg.dim, 2 * cfg.dim)
        self.out = nn.Linear(cfg.dim, action_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        init_weights(self)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        for lin in [b.modulation for b in self.blocks] + [self.final_modulation] + [b.cross.proj for b in self.blocks]:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def condition_tokens(
        self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor, state_BS: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected condition sequence; independent of tau, so samplers compute it once per decision."""
        return self.condition(text_BLE, text_mask_BL, state_BS)

    def forward(
        self,
        noisy_BKA: torch.Tensor,
        tau_B: torch.Tensor,
        interface: Interface,
        cond: tuple[torch.Tensor, torch.Tensor],
        action_mask_BKA: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity (B, K, A).  ``cond`` comes from :meth:`condition_tokens`."""
        if len(interface) != len(self.blocks):
            raise ValueError(f"interface has {len(interface)} layers, the expert has {len(self.blocks)}")
        mask = torch.ones_like(noisy_BKA) if action_mask_BKA is None else action_mask_BKA.to(noisy_BKA.dtype)
        x = self.action_in(torch.cat([noisy_BKA, mask], dim=-1)) + self.pos_embed
        time = self.time_mlp(timestep_embedding(tau_B, self.cfg.time_embed_dim).to(x.dtype))
        cond_BLM, cond_mask_BL = cond
        for block, (ctx_k, ctx_v) in zip(self.blocks, interface):
            x = block(x, time, ctx_k, ctx_v, cond_BLM, cond_mask_BL)
        shift, scale = self.final_modulation(F.silu(time))[:, None].chunk(2, dim=-1)
        return self.out(rms_norm(x) * (1 + scale) + shift)
