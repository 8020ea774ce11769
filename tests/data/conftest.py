"""A tiny, fully prepared LIBERO-layout dataset (shards, stats, tiny_text prompts, vjepa2_1_tiny latents)."""

from __future__ import annotations

import pytest

from data_prep.testing import prepare_tiny_libero
from vjepa_wam.models.config import WAMConfig

STRIDE, CHUNK, T = 4, 8, 24


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """3 task files x 2 demos of 24 frames at 32 px, one episode per shard (6 shards), latents every 4 steps."""
    return prepare_tiny_libero(
        tmp_path_factory.mktemp("tiny_libero"), n_files=3, n_demos=2, T=T, image_size=32, stride=STRIDE, chunk=CHUNK
    )


@pytest.fixture
def dm_kwargs(tiny_root):
    return {
        "root": str(tiny_root),
        "wam": WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=CHUNK),
        "batch_size": 4,
        "num_workers": 0,
        "decision_stride": STRIDE,
        "shuffle_buffer": 0,
        "seed": 3,
    }
