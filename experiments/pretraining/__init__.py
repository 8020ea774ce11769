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

from vjepa_wam.core.registry import Registry

#: objective name -> ``module:Class`` (imported when built)
OBJECTIVES: Registry[str] = Registry("pretraining objective")
OBJECTIVES.register("jepa", "experiments.pretraining.jepa:JEPAObjective")
OBJECTIVES.register("dino", "experiments.pretraining.dino:DINOObjective")
OBJECTIVES.register("vae", "experiments.pretraining.vae:VAEObjective")
OBJECTIVES.register("video_text", "experiments.pretraining.contrastive:VideoTextObjective")


def build_objective(kind: str, encoder: str, **options: object) -> PretrainObjective:
    """The objective ``kind`` (one of :data:`OBJECTIVES`) training registry encoder ``encoder``."""
    module, _, attr = OBJECTIVES.get(kind).partition(":")
    return getattr(importlib.import_module(module), attr)(encoder, **options)


__all__ = ["OBJECTIVES", "PretrainObjective", "build_objective"]
