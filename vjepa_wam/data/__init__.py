"""Data: episode / latent shard formats, sample construction, normalization and the datamodules.

``vjepa_wam.data.datamodules`` (Lightning) is imported on first use of its names, so ``import
vjepa_wam.data`` stays light.
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "WAMDataModule": "vjepa_wam.data.datamodules",
    "JointDataModule": "vjepa_wam.data.datamodules",
    "PretrainDataModule": "vjepa_wam.data.datamodules",
    "Normalizer": "vjepa_wam.data.normalization",
    "SampleSpec": "vjepa_wam.data.samples",
    "Episode": "vjepa_wam.data.shards",
    "TextTokenCache": "vjepa_wam.data.latent_cache",
}

__all__ = [
    "Episode",
    "JointDataModule",
    "Normalizer",
    "PretrainDataModule",
    "SampleSpec",
    "TextTokenCache",
    "WAMDataModule",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'vjepa_wam.data' has no attribute {name!r}")
