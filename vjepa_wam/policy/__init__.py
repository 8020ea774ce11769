"""The trained policy: :class:`WAMPolicy` (``policy``), its plain configuration :class:`PolicyConfig`
(``policy_config``, built from a training checkpoint or an export), the safetensors export (``export``) and the one
request type every caller builds, :class:`PolicyRequest` (``request``, with its wire form).

``vjepa_wam.serve`` (the websocket server and client) depends on this package, never the reverse.  The names below
are imported on first use, so ``import vjepa_wam.policy.request`` stays plain Python + numpy (simulator workers and
the light robot client import it without torch).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {"EpisodeNoise": "policy", "WAMPolicy": "policy", "PolicyConfig": "policy_config",
            "PolicyRequest": "request", "WireKeys": "request"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'vjepa_wam.policy' has no attribute {name!r}")
    return getattr(importlib.import_module(f"vjepa_wam.policy.{_EXPORTS[name]}"), name)
