"""Tiny models and inputs for the optimized inference path and the benchmark helpers (CPU, random init)."""

from __future__ import annotations

import pytest
import torch

from vjepa_wam.models import ActionExpertConfig, PredictorConfig, TokenGeometry, WorldActionModel

ENC_DIM, TEXT_DIM, STATE_DIM, ACTION_DIM, CHUNK, TEXT_TOKENS = 32, 24, 8, 7, 8, 5


def make_wam(enc_dim: int = ENC_DIM, views: int = 2, grid: tuple[int, int] = (4, 4), seed: int = 0) -> WorldActionModel:
    """2-layer model, re-initialized so that every path (interface, prompt, gates) carries signal."""
    torch.manual_seed(seed)
    model = WorldActionModel(
        enc_dim, TEXT_DIM, STATE_DIM, ACTION_DIM, CHUNK, TokenGeometry(views, grid, 1, 2),
        PredictorConfig(depth=2, dim=64, heads=4, head_dim=16, cond_heads=4),
        ActionExpertConfig(depth=2, dim=32, heads=4, head_dim=16, cond_heads=2, mlp_hidden=64, time_embed_dim=32),
    ).eval()  # fmt: skip
    with torch.no_grad():  # unit-gain weights: the actions depend on every path at O(1), not at 1e-4
        for name, p in model.named_parameters():
            if p.dim() == 2:
                p.normal_(0.0, p.shape[1] ** -0.5)
            elif not bool(p.any()) or name.endswith("bias"):
                p.normal_(0.0, 0.2)
    return model


def make_inputs(model: WorldActionModel, b: int = 2, seed: int = 1, padded: bool = True) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, TEXT_TOKENS, dtype=torch.bool)
    if padded:
        mask[0, 3:] = False
    return {
        "context": torch.randn(
            b, model.geometry.context_tokens, model.predictor.context_proj.in_features, generator=gen
        ),
        "text": torch.randn(b, TEXT_TOKENS, TEXT_DIM, generator=gen),
        "mask": mask,
        "state": torch.randn(b, STATE_DIM, generator=gen),
        "noise": torch.randn(b, CHUNK, ACTION_DIM, generator=gen),
    }


@pytest.fixture
def wam() -> WorldActionModel:
    return make_wam()


@pytest.fixture
def inputs(wam: WorldActionModel) -> dict[str, torch.Tensor]:
    return make_inputs(wam)


@pytest.fixture
def wam_factory():
    """``make_wam`` (fixtures are how test modules reach this file's helpers)."""
    return make_wam


@pytest.fixture
def inputs_factory():
    return make_inputs


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread in this directory's tests: on a shared 2-core machine, two OpenMP threads of tiny
    ops wait on each other whenever another process holds a core (measured here: ~70x slower); restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
