"""Shared LightningModule machinery for both training stages.

* The frozen visual encoder is rebuilt from its registry name (+ weights path) and kept OUT of the module
  tree, so its weights never enter a checkpoint; it runs only in online-latent mode (batches with VIDEO).
* AdamW (lr 1e-4, betas (0.9, 0.95), weight decay 0.01 by default, from YAML) with 5% linear warm-up then
  cosine decay to 0 over ``trainer.estimated_stepping_batches``.
* Flow noise and time are drawn from a generator seeded by (seed, global step), so an interrupted and resumed
  run reproduces the losses of an uninterrupted one.
* Checkpoints carry, under ``"vjepa_wam"``: the stage, encoder (with the sha256 of its weights) and text-encoder
  identity, normalization stats and the view names (``on_save_checkpoint``).
* ``setup`` runs before any step: it strict-loads the encoder weights (both latent modes) and compares the model
  with its datamodule and latent cache (encoder, text encoder, views and their order, tubelets, state / action
  widths, chunk, latent shapes), raising one line per problem that names the config field and the fix.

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
from vjepa_wam.settings import POSITIVE_INT, SEED, Free, Nested, Range, check_settings

CKPT_KEY = "vjepa_wam"
DEFAULT_VIEWS = ("agentview", "wrist")


def model_views(views: list[str] | None) -> list[str]:
    """The model's camera order (None: LIBERO's agent view + wrist); the data section follows it."""
    return list(views) if views else list(DEFAULT_VIEWS)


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


class StageModule(L.LightningModule):
    """Base of :class:`PredictorPretraining` and :class:`WorldActionTraining`.

    Args:
        encoder: frozen visual encoder registry name (``vjepa-wam encoders`` lists them).
        encoder_weights: local path (or hub id) of the official encoder weights; None = the entry's default
            (random init for tiny entries).
        image_size: encoder input resolution override (e.g. 256 for DROID); None = the entry's default.
        text_encoder: frozen text encoder registry name.
        text_encoder_path: local path (or hub id) of the text encoder weights.
        views: camera names in model order (view embeddings are matched by these names on transfer); None:
            LIBERO's ``["agentview", "wrist"]``.
        context_tubelets: observed tubelets per view.
        future_tubelets: predicted tubelets per view.
        state_dim: proprioceptive state dims.
        predictor: future-predictor hyper-parameters.
        optimizer: optimizer factory (AdamW lr 1e-4, betas (0.9, 0.95), weight decay 0.01 by default).
        warmup_fraction: fraction of the scheduled steps spent in linear warm-up.
        warmup_steps: absolute warm-up steps; overrides ``warmup_fraction`` when set (DROID: 5000).
        seed: seeds the per-step flow noise and time (deterministic resume); None: the run's ``seed_everything``.
        latent_map_every_n_steps: cadence of the PCA latent-map images in TensorBoard (0 = off).
        lr_multipliers: per-module learning-rate factors, keyed by parameter-name prefix (``{"model.expert": 2.0}``:
            the action expert at twice the optimizer's rate); the longest matching prefix wins.
    """

    stage: str = ""
    #: declared ranges of the arguments (``vjepa_wam.settings``), checked before anything is built
    SETTINGS = {
        "encoder": Free("a registry name: the encoder registry refuses an unknown one, suggesting the closest"),
        "encoder_weights": Free("a path or hub id: strict-loaded at setup, a bad file names this field"),
        "image_size": Range(lo=1, integer=True, optional=True, why="encoder input side in pixels; null: the entry's"),
        "text_encoder": Free("a registry name: the text-encoder registry refuses an unknown one"),
        "text_encoder_path": Free("a path or hub id, read by the text encoder"),
        "views": Free("camera names: compared with the dataset's stored views at setup"),
        "context_tubelets": POSITIVE_INT,
        "future_tubelets": POSITIVE_INT,
        "state_dim": POSITIVE_INT,
        "predictor": Nested(PredictorConfig),
        "optimizer": Free("an optimizer class and its arguments: the optimizer checks them"),
        "warmup_fraction": Range(lo=0, hi=1, why="a fraction of the scheduled steps"),
        "warmup_steps": Range(lo=0, integer=True, optional=True, why="null: warmup_fraction"),
        "seed": SEED,
        "latent_map_every_n_steps": Range(lo=0, integer=True, why="0 turns the latent maps off"),
        "lr_multipliers": Free("parameter-name prefixes -> factors: each is checked (> 0, a match) at optimizer setup"),
    }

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
        seed: int | None = None,
        latent_map_every_n_steps: int = 500,
        lr_multipliers: dict[str, float] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer"])
        check_settings("model.init_args", type(self), self.hparams)
        from vjepa_wam.encoders import encoder_entry
        from vjepa_wam.text import text_encoder_dim

        self.hparams.seed = K.run_seed(seed)  # resolved once, so a resumed run draws the same noise
        self.views = model_views(views)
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

    # -- frozen encoder (run in online-latent mode and in rollouts) -----------------------------------
    def load_frozen_encoder(self):
        """Build the frozen encoder on the CPU, strictly loading ``encoder_weights``; a bad file names the field."""
        if self.__dict__["_frozen_encoder"] is None:
            from vjepa_wam.encoders import build_encoder

            hp = self.hparams
            overrides = {} if hp.image_size is None else {"resolution": hp.image_size}
            try:
                self.__dict__["_frozen_encoder"] = build_encoder(hp.encoder, weights=hp.encoder_weights, **overrides)
            except (ValueError, FileNotFoundError) as err:
                if hp.encoder_weights is None:
                    raise
                raise type(err)(f"model.init_args.encoder_weights {hp.encoder_weights} ({hp.encoder}): {err}") from err
        return self.__dict__["_frozen_encoder"]

    @property
    def frozen_encoder(self):
        return self.load_frozen_encoder().to(self.device)

    # -- setup-time checks ------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Before any step: strict-load the encoder weights, then compare the model with its datamodule."""
        if self.hparams.encoder_weights is not None:
            self.load_frozen_encoder()
        from vjepa_wam.data.datamodules import WAMDataModule

        dm = getattr(self.trainer, "datamodule", None)
        if isinstance(dm, WAMDataModule):
            problems = self.check_data(dm)
            if problems:
                raise ValueError("\n".join(problems))  # one line per problem

    def check_data(self, dm) -> list[str]:
        """Problems between this model and a :class:`~vjepa_wam.data.datamodules.WAMDataModule`, one line each."""
        hp = self.hparams
        problems = [
            f"data.init_args.{name} {theirs!r} differs from model.init_args.{name} {ours!r}: the data section "
            f"follows the model section (drop data.init_args.{name})"
            for name, ours, theirs in (("encoder", hp.encoder, dm.encoder),
                                       ("image_size", hp.image_size, dm.image_size),
                                       ("encoder_weights", hp.encoder_weights, dm.encoder_weights),
                                       ("text_encoder", hp.text_encoder, dm.text_encoder))
            if ours != theirs
        ]
        if problems:
            return problems
        if dm.views != self.views:
            problems.append(f"model.init_args.views {self.views} but the data yields {dm.views}: rollouts would feed "
                            f"each camera into another's slot; set data.init_args.views {self.views} (or drop it)")
        g = self.geometry
        for name, ours, theirs in (("context_tubelets", g.context_tubelets, dm.spec.context_tubelets),
                                   ("future_tubelets", g.future_tubelets, dm.spec.future_tubelets)):
            if ours != theirs:
                offsets = list(dm.spec.clip_offsets)
                problems.append(f"model.init_args.{name} {ours} but data.init_args.clip_offsets {offsets} "
                                f"(context_frames {dm.spec.context_frames}) give {theirs}: "
                                f"set --model.init_args.{name} {theirs}")
        if dm.state_dim != hp.state_dim:
            problems.append(f"model.init_args.state_dim {hp.state_dim} but the dataset's state is {dm.state_dim}-d "
                            f"({dm.root}/manifest.json): set --model.init_args.state_dim {dm.state_dim}")
        if dm.text_dim != self.text_dim:
            problems.append(f"model.init_args.text_encoder {hp.text_encoder!r} is {self.text_dim}-d but the prompt "
                            f"cache holds {dm.text_dim}-d tokens: re-run `vjepa-wam-prep text --root {dm.root} "
                            f"--text-encoder {hp.text_encoder}`")
        if dm.latents == "cached" and not problems:
            problems += self._check_latent_shapes(dm)
        return problems

    def _check_latent_shapes(self, dm) -> list[str]:
        directory = dm.latent_directory()  # identity (by weights content) and sample geometry, or a clear error
        shapes = cached_latent_shapes(directory)
        g, dim = self.geometry, self.encoder_contract.dim
        expected = {"context": [g.context_tokens, dim], "target": [g.future_tokens, dim]}
        return [
            f"latent cache {directory} holds {key} latents {list(shapes[key])} but model.init_args.encoder "
            f"{self.hparams.encoder!r} (image_size {self.hparams.image_size}, views {self.views}) gives {want}: "
            f"rebuild the cache with `vjepa-wam-prep latents --root {dm.root} --encoder {self.hparams.encoder}`"
            for key, want in expected.items()
            if key in shapes and list(shapes[key]) != want
        ]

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
        with torch.no_grad():  # a metric: no graph (F.cosine_similarity cost 5 ms a step of the demo's fit here)
            cos = (F.normalize(pred_BND.detach().float(), dim=-1) * F.normalize(target_BND.float(), dim=-1)).sum(-1)
        cos = cos.mean()
        self.log(f"{split}/future_cos", cos, on_step=split == "train", on_epoch=split != "train", sync_dist=True)

    # -- checkpoints ----------------------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        from vjepa_wam.encoders import encoder_entry
        from vjepa_wam.encoders.registry import weights_identity

        hp = self.hparams
        return {
            "stage": self.stage,
            "encoder": {"name": hp.encoder, "weights": hp.encoder_weights,
                        "weights_sha256": weights_identity(hp.encoder, hp.encoder_weights), "image_size": hp.image_size,
                        "contract_key": self.encoder_contract.key(), "family": encoder_entry(hp.encoder).family},
            "text_encoder": {"name": hp.text_encoder, "path": hp.text_encoder_path},
            "views": self.views,
            "state_dim": hp.state_dim,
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
