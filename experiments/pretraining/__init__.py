"""Pretraining objectives of the encoder families, for the tiny registry architectures (plain ``nn.Module``s).

Each objective trains one registry encoder by its own family's recipe and exports it as the frozen encoder the
registry serves (``vjepa_wam.encoders.pretrained``):

* ``jepa``: V-JEPA masked latent prediction against an EMA target encoder (V-JEPA 2; with V-JEPA 2.1's
  architecture also its hierarchical targets, dense loss and image batches), :mod:`.jepa`;
* ``dino``: DINOv2 self-distillation (DINO and iBOT losses, KoLeo; DINOv3's Gram anchoring as an option),
  :mod:`.dino`;
* ``vae``: a WAN-like causal video VAE (reconstruction and KL, temporal compression), :mod:`.vae`;
* ``video_text``: InternVideo-like video-text contrastive learning against frozen MiniLM sentence embeddings,
  :mod:`.contrastive`.

``experiments.pretraining.module.EncoderPretraining`` runs an objective under Lightning; :mod:`.probe` checks the
result with linear probes against the random twin.
"""

from __future__ import annotations

import importlib

from experiments.pretraining.base import PretrainObjective

OBJECTIVES = {
    "jepa": "experiments.pretraining.jepa:JEPAObjective",
    "dino": "experiments.pretraining.dino:DINOObjective",
    "vae": "experiments.pretraining.vae:VAEObjective",
    "video_text": "experiments.pretraining.contrastive:VideoTextObjective",
}


def build_objective(kind: str, encoder: str, **options: object) -> PretrainObjective:
    """The objective ``kind`` (one of :data:`OBJECTIVES`) training registry encoder ``encoder``."""
    if kind not in OBJECTIVES:
        raise ValueError(f"unknown pretraining objective {kind!r}; expected one of {sorted(OBJECTIVES)}")
    module, _, attr = OBJECTIVES[kind].partition(":")
    return getattr(importlib.import_module(module), attr)(encoder, **options)


__all__ = ["OBJECTIVES", "PretrainObjective", "build_objective"]
