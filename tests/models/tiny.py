"""Tiny model factories and synthetic batches for model tests."""

from __future__ import annotations

import torch

from vjepa_wam import constants as K
from vjepa_wam.models import ActionExpertConfig, PredictorConfig, TokenGeometry, WorldActionModel

ENC_DIM, TEXT_DIM, STATE_DIM, ACTION_DIM, CHUNK = 32, 24, 8, 7, 8


def tiny_wam(
    geometry: TokenGeometry | None = None, future_queries: bool = True, seed: int = 0, depth: int = 2
) -> WorldActionModel:
    torch.manual_seed(seed)
    g = geometry or TokenGeometry(views=2, grid=(4, 4), context_tubelets=1, future_tubelets=2)
    pred = PredictorConfig(depth=depth, dim=64, heads=4, head_dim=16, cond_heads=4, future_queries=future_queries)
    exp = ActionExpertConfig(depth=depth, dim=32, heads=4, head_dim=16, cond_heads=2, mlp_hidden=64, time_embed_dim=32)
    return WorldActionModel(ENC_DIM, TEXT_DIM, STATE_DIM, ACTION_DIM, CHUNK, g, pred, exp)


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
