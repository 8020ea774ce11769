"""Shared LightningModule machinery for both training stages.

* The frozen visual encoder is rebuilt from its registry name (+ weights path) and kept OUT of the module
  tree, so its weights never enter a checkpoint; it runs only in online-latent mode (batches with VIDEO).
* AdamW (lr 1e-4, betas (0.9, 0.95), weight decay 0.01 by default, from YAML) with 5% linear warm-up then
  cosine decay to 0 over ``trainer.estimated_stepping_batches``.
* Flow noise and time are drawn from a generator seeded by (seed, global step), so an interrupted and resumed
  run reproduces the losses of an uninterrupted one.
* Checkpoints carry, under ``"vjepa_wam"``: the stage, encoder and text-encoder identity, normalization stats
  and the view names (``on_save_checkpoint``).

Shape letters as in ``vjepa_wam/constants.py``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import OptimizerCallable

from vjepa_wam import constants as K
from vjepa_wam.models.predictor import PredictorConfig, TokenGeometry

CKPT_KEY = "vjepa_wam"


def default_optimizer(params) -> torch.optim.Optimizer:
    return torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01)


def warmup_cosine(step: int, total: int, warmup_fraction: float) -> float:
    """LR multiplier: linear warm-up over ``warmup_fraction`` of ``total`` steps, then cosine to 0."""
    warmup = max(1, int(round(warmup_fraction * total)))
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


class StageModule(L.LightningModule):
    """Base of :class:`PredictorPretraining` and :class:`WorldActionTraining`.

    Args:
        encoder: frozen visual encoder registry name (``vjepa-wam encoders`` lists them).
        encoder_weights: local path (or hub id) of the official encoder weights; None = the entry's default
            (random init for tiny entries).
        image_size: encoder input resolution override (e.g. 256 for DROID); None = the entry's default.
        text_encoder: frozen text encoder registry name.
        text_encoder_path: local path (or hub id) of the text encoder weights.
        views: camera names in model order (view embeddings are matched by these names on transfer).
        context_tubelets: observed tubelets per view.
        future_tubelets: predicted tubelets per view.
        state_dim: proprioceptive state dims.
        predictor: future-predictor hyper-parameters.
        optimizer: optimizer factory (AdamW lr 1e-4, betas (0.9, 0.95), weight decay 0.01 by default).
        warmup_fraction: fraction of the scheduled steps spent in linear warm-up.
        warmup_steps: absolute warm-up steps; overrides ``warmup_fraction`` when set (DROID: 5000).
        seed: seeds the per-step flow noise and time (deterministic resume).
        latent_map_every_n_steps: cadence of the PCA latent-map images in TensorBoard (0 = off).
        lr_multipliers: per-module learning-rate factors, keyed by parameter-name prefix (``{"model.expert": 2.0}``:
            the action expert at twice the optimizer's rate); the longest matching prefix wins.
    """

    stage: str = ""

    def __init__(
        self,
        encoder: str = "vjepa2_1_vitl16",
        encoder_weights: str | None = None,
        image_size: int | None = None,
        text_encoder: str = "t5_v1_1_xxl",
        text_encoder_path: str | None = None,
        views: list[str] | None = None,
        context_tubelets: int = 1,
        future_tubelets: int = 4,
        state_dim: int = 8,
        predictor: PredictorConfig | None = None,
        optimizer: OptimizerCallable = default_optimizer,
        warmup_fraction: float = 0.05,
        warmup_steps: int | None = None,
        seed: int = 7,
        latent_map_every_n_steps: int = 500,
        lr_multipliers: dict[str, float] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer"])
        from vjepa_wam.encoders import encoder_entry
        from vjepa_wam.text import text_encoder_dim

        self.views = list(views or ["agentview", "wrist"])
        contract = encoder_entry(encoder).contract
        self.encoder_contract = contract if image_size is None else dataclasses.replace(contract, resolution=image_size)
        self.text_dim = text_encoder_dim(text_encoder)
        self.geometry = TokenGeometry(
            views=len(self.views),
            grid=self.encoder_contract.grid,
            context_tubelets=context_tubelets,
            future_tubelets=future_tubelets,
        )
        self.predictor_cfg = predictor or PredictorConfig()
        self.optimizer_factory = optimizer
        self.normalizer_state: dict | None = None
        self.__dict__["_frozen_encoder"] = None  # outside the module tree: never checkpointed

    # -- frozen encoder (online-latent mode only) --------------------------------------------------
    @property
    def frozen_encoder(self):
        if self.__dict__["_frozen_encoder"] is None:
            from vjepa_wam.encoders import build_encoder

            hp = self.hparams
            overrides = {} if hp.image_size is None else {"resolution": hp.image_size}
            self.__dict__["_frozen_encoder"] = build_encoder(hp.encoder, weights=hp.encoder_weights, **overrides)
        enc = self.__dict__["_frozen_encoder"]
        return enc.to(self.device)

    def latents(self, batch: dict) -> dict:
        """Fill CONTEXT_LATENTS / TARGET_LATENTS from VIDEO when the batch is online-mode."""
        if K.VIDEO in batch:
            video = batch.pop(K.VIDEO)
            enc, ctx = self.frozen_encoder, self.hparams.context_tubelets
            batch[K.CONTEXT_LATENTS] = enc.encode_context(video, ctx)
            batch[K.TARGET_LATENTS] = enc.encode_targets(video, ctx)
        for key in (K.CONTEXT_LATENTS, K.TARGET_LATENTS):
            if key in batch:
                batch[key] = batch[key].float()
        return batch

    def step_generator(self) -> torch.Generator:
        gen = torch.Generator(device=self.device)
        gen.manual_seed(int(self.hparams.seed) * 1_000_003 + int(self.global_step))
        return gen

    # -- steps: subclasses implement ``_step(batch, split) -> loss`` ------------------------------------
    def _step(self, batch: dict, split: str) -> torch.Tensor:
        raise TypeError(f"{type(self).__name__} must implement _step(batch, split)")

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._step(batch, "test")

    # -- optimisation ---------------------------------------------------------------------------
    def parameter_groups(self) -> list[dict[str, Any]]:
        """Trainable parameters grouped by their ``lr_multipliers`` factor (one group when none is set)."""
        multipliers = dict(self.hparams.get("lr_multipliers") or {})
        named = [(n, p) for n, p in self.named_parameters() if p.requires_grad]
        names = {n for n, _ in named}
        for prefix, factor in multipliers.items():
            if not any(n == prefix or n.startswith(prefix + ".") for n in names):
                raise ValueError(f"lr_multipliers key {prefix!r} matches no trainable parameter "
                                 f"(expected a parameter-name prefix such as 'model.expert')")
            if not (isinstance(factor, (int, float)) and factor > 0):
                raise ValueError(f"lr_multipliers[{prefix!r}] = {factor!r}: expected a positive number")
        groups: dict[float, list[torch.nn.Parameter]] = {}
        for name, param in named:
            matches = [k for k in multipliers if name == k or name.startswith(k + ".")]
            factor = float(multipliers[max(matches, key=len)]) if matches else 1.0
            groups.setdefault(factor, []).append(param)
        return [{"params": params, "lr_multiplier": factor} for factor, params in groups.items()]

    def build_optimizer(self) -> torch.optim.Optimizer:
        """The configured optimizer over the trainable parameters, each group at its ``lr_multipliers`` rate."""
        groups = self.parameter_groups()
        opt = self.optimizer_factory(groups if len(groups) > 1 else groups[0]["params"])
        for group in opt.param_groups:
            group["lr"] *= group.get("lr_multiplier", 1.0)
        return opt

    def configure_optimizers(self):
        opt = self.build_optimizer()
        total = max(1, int(self.trainer.estimated_stepping_batches))
        hp = self.hparams
        fraction = hp.warmup_fraction if hp.warmup_steps is None else hp.warmup_steps / total
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, total, fraction))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def on_before_optimizer_step(self, optimizer) -> None:
        norms = [p.grad.detach().norm() for p in self.parameters() if p.grad is not None]
        if norms:
            self.log("train/grad_norm", torch.stack(norms).norm(), on_step=True, prog_bar=False)

    def log_future_metrics(self, split: str, pred_BND: torch.Tensor | None, target_BND: torch.Tensor | None) -> None:
        if pred_BND is None or target_BND is None:
            return
        cos = F.cosine_similarity(pred_BND.float(), target_BND.float(), dim=-1).mean()
        self.log(f"{split}/future_cos", cos, on_step=split == "train", on_epoch=split != "train", sync_dist=True)

    # -- checkpoints ----------------------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        from vjepa_wam.encoders import encoder_entry

        hp = self.hparams
        return {
            "stage": self.stage,
            "encoder": {"name": hp.encoder, "weights": hp.encoder_weights, "image_size": hp.image_size,
                        "contract_key": self.encoder_contract.key(), "family": encoder_entry(hp.encoder).family},
            "text_encoder": {"name": hp.text_encoder, "path": hp.text_encoder_path},
            "views": self.views,
        }

    def on_fit_start(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        normalizer = getattr(dm, "normalizer", None)
        if normalizer is not None:
            self.normalizer_state = normalizer.state_dict()

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[CKPT_KEY] = {**self.identity(), "normalizer": self.normalizer_state}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        meta = checkpoint.get(CKPT_KEY)
        if meta is None or meta.get("stage") != self.stage:
            found = None if meta is None else meta.get("stage")
            raise ValueError(
                f"checkpoint is of stage {found!r}, this run is {self.stage!r}: resume needs a checkpoint of the same "
                "stage (use --ckpt_path with a predictor_pretraining checkpoint to initialize a world_action run)"
            )
        self.normalizer_state = meta.get("normalizer")
