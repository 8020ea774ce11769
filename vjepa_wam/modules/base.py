"""Shared LightningModule machinery for both training stages.

* The frozen visual encoder is rebuilt from its registry name (+ weights path) and kept OUT of the module
  tree, so its weights never enter a checkpoint; it runs only in online-latent mode (batches with VIDEO).
* AdamW (lr 1e-4, betas (0.9, 0.95), weight decay 0.01 by default, from YAML) with 5% linear warm-up then
  cosine decay to 0 over ``trainer.estimated_stepping_batches``.
* Flow noise and time are drawn from a generator seeded by (seed, global step), so an interrupted and resumed
  run reproduces the losses of an uninterrupted one.
* The model's settings are one object, ``wam`` (:class:`~vjepa_wam.models.config.WAMConfig`); the datamodule
  receives the same object (linked by ``vjepa-wam``).
* Checkpoints carry, under ``"vjepa_wam"``: the stage, the ``WAMConfig`` whole (``"wam"``), the encoder (with the
  sha256 of its weights) and text-encoder identity, normalization stats and the view names (``on_save_checkpoint``).
* ``setup`` runs before any step: it strict-loads the encoder weights (both latent modes) and compares the model
  with its datamodule and latent cache (the same ``WAMConfig``, tubelets against the clip offsets, state / action
  widths against the dataset, latent shapes), raising one line per problem that names the config field and the fix.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import OptimizerCallable

from vjepa_wam.core import constants as K
from vjepa_wam.models.config import WAMConfig, as_wam_config
from vjepa_wam.core.checkpoint_file import allow_config_classes
from vjepa_wam.core.settings import SEED, Free, Nested, Range, check_settings

CKPT_KEY = "vjepa_wam"
#: where the model's settings live in a run's config (``--model.init_args.wam.encoder NAME``)
WAM_SECTION = "model.init_args.wam"


def cached_latent_shapes(directory) -> dict[str, list[int]]:
    """Per-sample latent shapes recorded in a latent cache's manifest (``{"context": [N, D], "target": [N, D]}``)."""
    from vjepa_wam.data.latent_cache import load_latent_manifest

    return load_latent_manifest(directory).get("shapes") or {}


def default_optimizer(params) -> torch.optim.Optimizer:
    return torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01)


def warmup_cosine(step: int, total: int, warmup_fraction: float) -> float:
    """LR multiplier: linear warm-up over ``warmup_fraction`` of ``total`` steps, then cosine to 0."""
    warmup = max(1, int(round(warmup_fraction * total)))
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


# Lightning reads checkpoints with ``weights_only``: the config classes a stage module's hyper-parameters hold are the
# project's own dataclasses (``vjepa_wam.core.checkpoint_file.allowed_globals``), allowed for every such read.
allow_config_classes()

class StageModule(L.LightningModule):
    """Base of :class:`PredictorPretraining` and :class:`WorldActionTraining`.

    Args:
        wam: the model's settings (:class:`~vjepa_wam.models.config.WAMConfig`: encoder, text encoder, views, widths,
            chunk, tubelets, predictor, expert, Euler steps, blind); None: its defaults (the paper's LIBERO recipe).
        optimizer: optimizer factory (AdamW lr 1e-4, betas (0.9, 0.95), weight decay 0.01 by default).
        warmup_fraction: fraction of the scheduled steps spent in linear warm-up.
        warmup_steps: absolute warm-up steps; overrides ``warmup_fraction`` when set (DROID: 5000).
        seed: seeds the per-step flow noise and time (deterministic resume); None: the run's ``seed_everything``.
        latent_map_every_n_steps: cadence of the PCA latent-map images in TensorBoard (0 = off).
        lr_multipliers: per-module learning-rate factors, keyed by parameter-name prefix (``{"model.expert": 2.0}``:
            the action expert at twice the optimizer's rate); the longest matching prefix wins.
    """

    stage: str = ""
    #: declared ranges of the arguments (``vjepa_wam.core.settings``), checked before anything is built
    SETTINGS = {
        "wam": Nested(WAMConfig),
        "optimizer": Free("an optimizer class and its arguments: the optimizer checks them"),
        "warmup_fraction": Range(lo=0, hi=1, why="a fraction of the scheduled steps"),
        "warmup_steps": Range(lo=0, integer=True, optional=True, why="null: warmup_fraction"),
        "seed": SEED,
        "latent_map_every_n_steps": Range(lo=0, integer=True, why="0 turns the latent maps off"),
        "lr_multipliers": Free("parameter-name prefixes -> factors: each is checked (> 0, a match) at optimizer setup"),
    }

    def __init__(
        self,
        wam: WAMConfig | None = None,
        optimizer: OptimizerCallable = default_optimizer,
        warmup_fraction: float = 0.05,
        warmup_steps: int | None = None,
        seed: int | None = None,
        latent_map_every_n_steps: int = 500,
        lr_multipliers: dict[str, float] | None = None,
    ) -> None:
        super().__init__()
        self.wam = as_wam_config(wam, WAM_SECTION)
        self.save_hyperparameters(ignore=["optimizer", "wam"])
        self.hparams.wam = self.wam  # recorded whole (and as plain values in the checkpoint's vjepa_wam entry)
        check_settings("model.init_args", type(self), self.hparams)
        self.hparams.seed = K.run_seed(seed)  # resolved once, so a resumed run draws the same noise
        self.views = list(self.wam.views)
        self.encoder_contract = self.wam.encoder_contract()
        self.text_dim = self.wam.text_dim()
        self.geometry = self.wam.geometry()
        self.predictor_cfg = self.wam.predictor
        self.optimizer_factory = optimizer
        self.normalizer_state: dict | None = None
        self.__dict__["_frozen_encoder"] = None  # outside the module tree: never checkpointed

    # -- frozen encoder (run in online-latent mode and in rollouts) -----------------------------------
    def load_frozen_encoder(self):
        """Build the frozen encoder on the CPU, strictly loading ``encoder_weights``; a bad file names the field."""
        if self.__dict__["_frozen_encoder"] is None:
            wam = self.wam
            try:
                self.__dict__["_frozen_encoder"] = wam.build_encoder()
            except (ValueError, FileNotFoundError) as err:
                if wam.encoder_weights is None:
                    raise
                raise type(err)(f"{WAM_SECTION}.encoder_weights {wam.encoder_weights} ({wam.encoder}): {err}") from err
        return self.__dict__["_frozen_encoder"]

    @property
    def frozen_encoder(self):
        return self.load_frozen_encoder().to(self.device)

    # -- setup-time checks ------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Before any step: strict-load the encoder weights, then compare the model with its datamodule."""
        if self.wam.encoder_weights is not None:
            self.load_frozen_encoder()
        from vjepa_wam.data.datamodules import WAMDataModule

        dm = getattr(self.trainer, "datamodule", None)
        if isinstance(dm, WAMDataModule):
            problems = self.check_data(dm)
            if problems:
                raise ValueError("\n".join(problems))  # one line per problem

    def check_data(self, dm) -> list[str]:
        """Problems between this model and a :class:`~vjepa_wam.data.datamodules.WAMDataModule`, one line each."""
        wam = self.wam
        if dm.wam != wam:
            differ = [f.name for f in dataclasses.fields(wam) if getattr(dm.wam, f.name) != getattr(wam, f.name)]
            return [f"data.init_args.wam differs from {WAM_SECTION} in {differ}: the data section follows the model "
                    f"section (drop data.init_args.wam)"]
        problems = []
        g = self.geometry
        for name, ours, theirs in (("context_tubelets", g.context_tubelets, dm.spec.context_tubelets),
                                   ("future_tubelets", g.future_tubelets, dm.spec.future_tubelets)):
            if ours != theirs:
                offsets = list(dm.spec.clip_offsets)
                problems.append(f"{WAM_SECTION}.{name} {ours} but data.init_args.clip_offsets {offsets} "
                                f"(context_frames {dm.spec.context_frames}) give {theirs}: "
                                f"set --{WAM_SECTION}.{name} {theirs}")
        if dm.state_dim != wam.state_dim:
            problems.append(f"{WAM_SECTION}.state_dim {wam.state_dim} but the dataset's state is {dm.state_dim}-d "
                            f"({dm.root}/manifest.json): set --{WAM_SECTION}.state_dim {dm.state_dim}")
        if dm.text_dim != self.text_dim:
            problems.append(f"{WAM_SECTION}.text_encoder {wam.text_encoder!r} is {self.text_dim}-d but the prompt "
                            f"cache holds {dm.text_dim}-d tokens: re-run `vjepa-wam-prep text --root {dm.root} "
                            f"--text-encoder {wam.text_encoder}`")
        if dm.latents == "cached" and not problems:
            problems += self._check_latent_shapes(dm)
        return problems

    def _check_latent_shapes(self, dm) -> list[str]:
        directory = dm.latent_directory()  # identity (by weights content) and sample geometry, or a clear error
        shapes = cached_latent_shapes(directory)
        g, dim = self.geometry, self.encoder_contract.dim
        expected = {"context": [g.context_tokens, dim], "target": [g.future_tokens, dim]}
        return [
            f"latent cache {directory} holds {key} latents {list(shapes[key])} but {WAM_SECTION}.encoder "
            f"{self.wam.encoder!r} (image_size {self.wam.image_size}, views {self.views}) gives {want}: "
            f"rebuild the cache with `vjepa-wam-prep latents --root {dm.root} --config <this run's config>`"
            for key, want in expected.items()
            if key in shapes and list(shapes[key]) != want
        ]

    def latents(self, batch: dict) -> dict:
        """Fill CONTEXT_LATENTS / TARGET_LATENTS from VIDEO when the batch is online-mode."""
        if K.VIDEO in batch:
            video = batch.pop(K.VIDEO)
            enc, ctx = self.frozen_encoder, self.wam.context_tubelets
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
        connector = getattr(self.trainer, "_logger_connector", None)  # Lightning's; absent: compute every step
        if connector is not None and not connector.should_update_logs:
            return  # a step metric is written every log_every_n_steps: the norm costs 4 ms of a 150 ms demo step
        norms = [p.grad.detach().norm() for p in self.parameters() if p.grad is not None]
        if norms:
            self.log("train/grad_norm", torch.stack(norms).norm(), on_step=True, prog_bar=False)

    def log_future_metrics(self, split: str, pred_BND: torch.Tensor | None, target_BND: torch.Tensor | None) -> None:
        if pred_BND is None or target_BND is None:
            return
        with torch.no_grad():  # a metric: no graph (F.cosine_similarity cost 5 ms a step of the demo's fit here)
            cos = (F.normalize(pred_BND.detach().float(), dim=-1) * F.normalize(target_BND.float(), dim=-1)).sum(-1)
        cos = cos.mean()
        self.log(f"{split}/future_cos", cos, on_step=split == "train", on_epoch=split != "train", sync_dist=True)

    # -- checkpoints ----------------------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        from vjepa_wam.encoders import encoder_entry
        from vjepa_wam.encoders.registry import weights_identity

        wam = self.wam
        return {
            "stage": self.stage,
            "wam": wam.to_dict(),  # the model's settings, whole (PolicyConfig reads them back)
            "encoder": {"name": wam.encoder, "weights": wam.encoder_weights,
                        "weights_sha256": weights_identity(wam.encoder, wam.encoder_weights),
                        "image_size": wam.image_size, "contract_key": self.encoder_contract.key(),
                        "family": encoder_entry(wam.encoder).family},
            "text_encoder": {"name": wam.text_encoder, "path": wam.text_encoder_path},
            "views": self.views,
            "state_dim": wam.state_dim,
        }

    def on_fit_start(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        normalizer = getattr(dm, "normalizer", None)
        if normalizer is not None:
            self.normalizer_state = normalizer.state_dict()
        plan = getattr(dm, "batch_plan", None)
        if plan and self.logger is not None and hasattr(self.logger.experiment, "add_text"):
            self.logger.experiment.add_text("batch", plan["message"], global_step=self.global_step)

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
