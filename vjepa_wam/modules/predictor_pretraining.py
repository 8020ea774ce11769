"""Stage 1: predictor-only pretraining on action-free video (paper Sec. 5.4, appendix "Predictor-only pretraining").

The future predictor alone regresses the layer-normed future latents of the frozen encoder with the L1 loss of
paper Eq. 7, conditioned on the instruction and the observed state; no action expert, no action labels.
"""

from __future__ import annotations

import torch

from vjepa_wam.core import constants as K
from vjepa_wam.models.wam import future_l1
from vjepa_wam.modules.base import StageModule


class PredictorPretraining(StageModule):
    """Future-latent pretraining of the predictor (all arguments: :class:`StageModule`; of ``wam``, the action
    fields ``action_dim``, ``chunk``, ``expert``, ``euler_steps`` and ``blind`` are unused)."""

    stage = "predictor_pretraining"

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        if not self.predictor_cfg.future_queries:
            raise ValueError("predictor pretraining needs future queries (predictor.future_queries=true)")
        self.predictor = self.wam.build_predictor()

    def _step(self, batch: dict, split: str) -> torch.Tensor:
        batch = self.latents(batch)
        out = self.predictor(batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])
        loss = future_l1(out.future_BND, batch[K.TARGET_LATENTS])
        on_step = split == "train"
        bs = batch[K.STATE].shape[0]
        self.log(f"{split}/{K.LOSS_FUTURE}", loss, on_step=on_step, on_epoch=not on_step, batch_size=bs, sync_dist=True)
        self.log(f"{split}/{K.LOSS_TOTAL}", loss, on_step=on_step, on_epoch=not on_step, batch_size=bs,
                 prog_bar=True, sync_dist=True)
        self.log_future_metrics(split, out.future_BND, batch[K.TARGET_LATENTS])
        self.last_future = (out.future_BND.detach(), batch[K.TARGET_LATENTS].detach())
        return loss

