"""Tiny models and inputs for the optimized inference path and the benchmark helpers (CPU, random init)."""

from __future__ import annotations

import pytest
import torch

from tests.models.tiny import ACTION_DIM, CHUNK, STATE_DIM, TEXT_DIM, tiny_wam_config
from vjepa_wam.models import WorldActionModel

TEXT_TOKENS = 5


def make_wam(
    encoder: str = "dinov2_tiny", image_size: int | None = 32, views: int = 2, seed: int = 0
) -> WorldActionModel:
    """2-layer model of :func:`tests.models.tiny.tiny_wam_config` (``image_size`` sets the grid, None: the encoder's
    own), re-initialized so that every path (interface, prompt, gates) carries signal."""
    torch.manual_seed(seed)
    model = tiny_wam_config(encoder, image_size, views).build_model().eval()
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
