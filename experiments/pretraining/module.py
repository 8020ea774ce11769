"""The encoder-pretraining stage: one family's objective on the simulator video corpus, under Lightning.

``vjepa-wam fit --config configs/encoder_pretrain/<encoder>.yaml`` trains a tiny registry encoder by its family's
objective (``experiments.pretraining``) on random clips of the corpus (``experiments.pretraining.corpus``);
``python -m experiments.encoder_pretrain`` drives all of them, exports the encoders and probes them.

A run is bounded in time by ``vjepa_wam.callbacks.TimeBudget`` (which also checkpoints it for resuming), and every
schedule follows the share of the run done, ``progress``: the spent share of that budget (or of
``trainer.max_steps``, whichever is larger), so a schedule ends with the budget however fast the machine is.  The
objective's schedules (EMA momentum, teacher temperature) read it, and AdamW's learning rate is set from it before
every step: linear warm-up over ``warmup_fraction``, then cosine decay (``vjepa_wam.modules.base.warmup_cosine``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch

from experiments.pretraining import OBJECTIVES, build_objective
from vjepa_wam.modules.base import CKPT_KEY, warmup_cosine
from vjepa_wam.core.settings import Free, OneOf, Range, check_settings


class EncoderPretraining(L.LightningModule):
    """Trains one encoder by one pretraining objective.

    Args:
        objective: ``jepa``, ``dino``, ``vae`` or ``video_text`` (``experiments.pretraining.OBJECTIVES``).
        encoder: registry name of the tiny encoder trained (its seeded random init is the starting point).
        options: the objective's own arguments (see its class).
        lr: AdamW peak learning rate.
        weight_decay: AdamW weight decay.
        betas: AdamW betas.
        warmup_fraction: share of the run (``progress``) in linear warm-up.
    """

    stage = "encoder_pretraining"
    SETTINGS = {
        "objective": OneOf(tuple(OBJECTIVES.names())),
        "encoder": Free("a tiny registry encoder: the registry refuses an unknown name"),
        "options": Free("the objective's own arguments: its class refuses an unknown one"),
        "lr": Range(lo=0, lo_open=True, why="AdamW peak learning rate"),
        "weight_decay": Range(lo=0),
        "betas": Free("a pair in [0, 1): AdamW checks it"),
        "warmup_fraction": Range(lo=0, hi=1, why="a share of the run"),
    }

    def __init__(
        self,
        objective: str = "jepa",
        encoder: str = "vjepa2_1_tiny_p16",
        options: dict[str, Any] | None = None,
        lr: float = 1e-3,
        weight_decay: float = 0.04,
        betas: tuple[float, float] = (0.9, 0.98),
        warmup_fraction: float = 0.1,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        check_settings("model.init_args", type(self), self.hparams)
        self.objective = build_objective(objective, encoder, **(options or {}))

    def progress(self) -> float:
        """The share of the run done: of the TimeBudget's seconds or of ``trainer.max_steps``, the larger."""
        from vjepa_wam.callbacks.time_budget import TimeBudget

        steps = (
            self.global_step / self.trainer.max_steps if self.trainer.max_steps and self.trainer.max_steps > 0 else 0
        )
        budgets = [c for c in self.trainer.callbacks if isinstance(c, TimeBudget)]
        spent = max((c.elapsed / c.seconds for c in budgets), default=0.0)
        return min(1.0, max(steps, spent))

    def on_train_batch_start(self, *args: Any) -> None:
        scale = warmup_cosine(round(1000 * self.progress()), 1000, self.hparams.warmup_fraction)
        for group in self.optimizers().optimizer.param_groups:
            group["lr"] = self.hparams.lr * scale

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        losses = self.objective.loss(batch, self.progress())
        self.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, prog_bar=False)
        self.log_dict(
            {"train/lr": self.optimizers().optimizer.param_groups[0]["lr"], "train/progress": self.progress()}
        )
        return losses["loss"]

    def on_train_batch_end(self, *args: Any) -> None:
        self.objective.after_step(self.progress())

    def configure_optimizers(self) -> torch.optim.Optimizer:
        params = [p for p in self.objective.parameters() if p.requires_grad]
        hp = self.hparams
        return torch.optim.AdamW(params, lr=hp.lr, betas=tuple(hp.betas), weight_decay=hp.weight_decay)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[CKPT_KEY] = {
            "stage": self.stage,
            "encoder": self.hparams.encoder,
            "objective": self.hparams.objective,
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        meta = checkpoint.get(CKPT_KEY) or {}
        if meta.get("stage") != self.stage or meta.get("encoder") != self.hparams.encoder:
            raise ValueError(
                f"checkpoint of stage {meta.get('stage')!r} (encoder {meta.get('encoder')!r}) cannot resume "
                f"{self.stage} of {self.hparams.encoder!r}"
            )

    @classmethod
    def exported_encoder(cls, checkpoint: str | Path):
        """The frozen encoder a checkpoint of this stage exports (``objective.export()``)."""
        module = cls.load_from_checkpoint(str(checkpoint), map_location="cpu")
        return module.objective.export()
