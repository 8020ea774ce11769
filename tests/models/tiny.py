"""Tiny model configs, models and synthetic batches for model tests.

The model is built the one way the project builds it, ``WAMConfig.build_model``: a tiny registry encoder
(``dinov2_tiny``: 32-d features; at 32 px a 4 x 4 grid) and the tiny random text encoder (32-d) give the widths.
"""

from __future__ import annotations

import dataclasses

import torch

from vjepa_wam.core import constants as K
from vjepa_wam.models import ActionExpertConfig, PredictorConfig, WorldActionModel
from vjepa_wam.models.config import WAMConfig


def tiny_wam_config(
    encoder: str = "dinov2_tiny", image_size: int | None = 32, views: int = 2, future_queries: bool = True,
    depth: int = 2,
) -> WAMConfig:
    """A 2-layer model over ``views`` cameras, 1 context + 2 future tubelets, chunks of 8 (``image_size`` sets the
    grid: side // patch, None the entry's own)."""
    return WAMConfig(
        encoder=encoder, image_size=image_size, text_encoder="tiny_text", views=[f"cam{i}" for i in range(views)],
        state_dim=8, action_dim=7, chunk=8, context_tubelets=1, future_tubelets=2,
        predictor=PredictorConfig(depth=depth, dim=64, heads=4, head_dim=16, cond_heads=4,
                                  future_queries=future_queries),
        expert=ActionExpertConfig(depth=depth, dim=32, heads=4, head_dim=16, cond_heads=2, mlp_hidden=64,
                                  time_embed_dim=32),
    ).checked()  # fmt: skip


TINY = tiny_wam_config()
ENC_DIM, TEXT_DIM = TINY.encoder_contract().dim, TINY.text_dim()
STATE_DIM, ACTION_DIM, CHUNK = TINY.state_dim, TINY.action_dim, TINY.chunk


def tiny_wam(future_queries: bool = True, seed: int = 0, depth: int = 2) -> WorldActionModel:
    torch.manual_seed(seed)
    return dataclasses.replace(
        TINY, predictor=dataclasses.replace(TINY.predictor, depth=depth, future_queries=future_queries),
        expert=dataclasses.replace(TINY.expert, depth=depth),
    ).build_model()  # fmt: skip


def randomize_zero_inits(model: torch.nn.Module, std: float = 0.05) -> None:
    """Give zero-initialized gates/queries small random values so every path carries signal."""
    with torch.no_grad():
        for p in model.parameters():
            if torch.count_nonzero(p) == 0 and p.dim() > 0:
                p.normal_(0, std)


def tiny_batch(model: WorldActionModel, b: int = 3, seed: int = 1) -> dict:
    g = model.geometry
    gen = torch.Generator().manual_seed(seed)
    text_mask = torch.ones(b, 5, dtype=torch.bool)
    text_mask[0, 3:] = False
    action_mask = torch.ones(b, CHUNK, ACTION_DIM, dtype=torch.bool)
    action_mask[1, 5:] = False  # an episode end
    return {
        K.CONTEXT_LATENTS: torch.randn(b, g.context_tokens, ENC_DIM, generator=gen),
        K.TARGET_LATENTS: torch.nn.functional.layer_norm(
            torch.randn(b, g.future_tokens, ENC_DIM, generator=gen), (ENC_DIM,)
        ),
        K.TEXT_TOKENS: torch.randn(b, 5, TEXT_DIM, generator=gen),
        K.TEXT_MASK: text_mask,
        K.STATE: torch.randn(b, STATE_DIM, generator=gen),
        K.ACTIONS: torch.rand(b, CHUNK, ACTION_DIM, generator=gen) * 2 - 1,
        K.ACTION_MASK: action_mask,
    }
