"""Flow-matching action expert (paper Sec. 3.2, docs/reference.md "Action expert").

DiT blocks of width M_a with adaptive RMSNorm on the flow time (scale, shift, gate from a
zero-initialized Linear), SwiGLU MLP, learned chunk-position embeddings.  At layer j the action
queries attend jointly to [context K_j (RoPE); action K] and [context V_j; action V] (paper Eq. 6),
where (K_j, V_j) is the predictor's context interface of the same layer; predictor tokens never attend
to action tokens.  A separate condition cross-attention (RMSNorm, zero-init output) reads
[text tokens; state token].

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.models.cache import KV, ActionContext, ConditionKV, JointKV, TimeConditioning
from vjepa_wam.models.layers import ConditionProjection, CrossAttention, init_weights
from vjepa_wam.models.predictor import Interface
from vjepa_wam.nn.attention import merge_heads, split_heads
from vjepa_wam.core.settings import POSITIVE_INT, Range, Setting


@dataclass
class ActionExpertConfig:
    """Action expert hyper-parameters (paper Table 7; docs/reference.md "Action expert").

    Args:
        depth: DiT blocks; must equal the predictor depth (layer j reads predictor layer j).
        dim: hidden width.
        heads: joint-attention heads; must equal the predictor's heads.
        head_dim: joint-attention head dim; must equal the predictor's head dim.
        cond_heads: condition cross-attention heads (head dim ``head_dim``).
        mlp_hidden: SwiGLU hidden width.
        time_embed_dim: sinusoidal flow-time features before the time MLP.
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "depth": POSITIVE_INT, "dim": POSITIVE_INT, "heads": POSITIVE_INT, "head_dim": POSITIVE_INT,
        "cond_heads": POSITIVE_INT, "mlp_hidden": POSITIVE_INT,
        "time_embed_dim": Range(lo=2, integer=True, why="sine and cosine features: at least 2"),
    }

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


def valid_dims(action_mask_BKA: torch.Tensor) -> torch.Tensor:
    """The input's mask channel: per action dimension, valid at any chunk step, the same at every step (B, K, A).

    The chunk's time padding (rows past an episode's end) belongs to the loss alone.  Fed to the model it tells a
    training sample how many steps remain before its demonstration ends, a cue no decision at inference has (there
    the mask is all ones): LIBERO demonstrations end at the success, so a policy trained with it learned to release
    the object when the padding said the end was near, and at inference, never seeing padding, never released.
    """
    return action_mask_BKA.any(dim=1, keepdim=True).expand_as(action_mask_BKA)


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

    def time_modulation(self, time_BM: torch.Tensor) -> torch.Tensor:
        """(B, 1, 6 M) shift / scale / gate of the attention and the MLP at flow-time features ``time_BM``."""
        return self.modulation(F.silu(time_BM))[:, None]

    def forward(
        self,
        x_BKM: torch.Tensor,
        modulation_B16M: torch.Tensor,
        joint: JointKV,
        cond_kv: KV,
        cond_mask_BL: torch.Tensor | None,
    ) -> torch.Tensor:
        """One block over precomputed inputs: ``modulation_B16M`` (:meth:`time_modulation`), this layer's joint
        K/V holding the predictor interface, and its condition K/V (``CrossAttention.keys_values``)."""
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = modulation_B16M.chunk(6, dim=-1)
        h = rms_norm(x_BKM) * (1 + scale_a) + shift_a
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(h).chunk(3, dim=-1))
        k, v = joint.with_actions(k, v)  # Eq. 6: [R3D(K_c); K_a], [V_c; V_a]
        x_BKM = x_BKM + gate_a * self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))
        x_BKM = x_BKM + self.cross(self.cond_norm(x_BKM), cond_kv, cond_mask_BL)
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

    def prompt_kv(self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None) -> ConditionKV:
        """Per-layer text K/V of an instruction (cacheable per prompt); ``text_mask_BL`` None: all tokens valid."""
        return self.condition.prompt_kv([b.cross for b in self.blocks], text_BLE, text_mask_BL)

    def condition_kv(self, prompt: ConditionKV, state_BS: torch.Tensor) -> ConditionKV:
        """Per-layer [text; state] K/V; independent of tau, so samplers compute it once per decision."""
        return self.condition.condition_kv([b.cross for b in self.blocks], prompt, state_BS)

    def time_conditioning(self, tau_B: torch.Tensor) -> TimeConditioning:
        """Every block's modulation and the output norm's at flow times ``tau_B`` (one row per time)."""
        dtype = self.time_mlp[0].weight.dtype
        time = self.time_mlp(timestep_embedding(tau_B, self.cfg.time_embed_dim).to(dtype))
        final = self.final_modulation(F.silu(time))[:, None]
        return TimeConditioning([b.time_modulation(time) for b in self.blocks], final)

    def velocity(
        self,
        noisy_BKA: torch.Tensor,
        time: TimeConditioning,
        context: ActionContext,
        action_mask_BKA: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity (B, K, A) at the noisy chunk over a cached context (:meth:`WorldActionModel.action_context`).

        The one evaluation of the velocity field: training, ``predict_actions``' Euler loop, the optimized core and
        guided samplers all call it.  Differentiable in ``noisy_BKA`` (the context is read, never written).
        ``action_mask_BKA`` (training) enters the input as :func:`valid_dims`: its time padding does not.
        """
        if len(context.joint) != len(self.blocks):
            raise ValueError(f"interface has {len(context.joint)} layers, the expert has {len(self.blocks)}")
        if action_mask_BKA is None:
            mask = torch.ones_like(noisy_BKA)
        else:
            mask = valid_dims(action_mask_BKA).to(noisy_BKA.dtype)
        x = self.action_in(torch.cat([noisy_BKA, mask], dim=-1)) + self.pos_embed
        cond = context.cond
        for block, mod, joint, kv in zip(self.blocks, time.blocks, context.joint, cond.layers):
            x = block(x, mod, joint, kv, cond.mask_BL)
        shift, scale = time.final.chunk(2, dim=-1)
        return self.out(rms_norm(x) * (1 + scale) + shift)

    def forward(
        self,
        noisy_BKA: torch.Tensor,
        tau_B: torch.Tensor,
        interface: Interface,
        cond: ConditionKV,
        action_mask_BKA: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity (B, K, A) at per-sample flow times ``tau_B`` (training); ``cond`` from :meth:`condition_kv`."""
        context = ActionContext([JointKV(k, v) for k, v in interface], cond)
        return self.velocity(noisy_BKA, self.time_conditioning(tau_B), context, action_mask_BKA)
