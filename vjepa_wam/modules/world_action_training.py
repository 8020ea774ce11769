"""Stage 2: joint world-action training (paper Sec. 3.3): L_action + lambda_future * L_future.

Controls of paper Table 7 are config switches: ``predictor.future_queries: false`` (context-only) and
``lambda_future: 0`` (no future loss).  ``init_predictor_from`` (or ``--ckpt_path`` with a predictor-pretraining
checkpoint, see ``vjepa_wam/cli.py``) transfers a pretrained predictor with a fresh action expert.
"""

from __future__ import annotations

import torch
from lightning.pytorch.utilities import rank_zero_info

from vjepa_wam import constants as K
from vjepa_wam.models.action_expert import ActionExpertConfig
from vjepa_wam.models.wam import WorldActionModel
from vjepa_wam.modules.base import CKPT_KEY, StageModule
from vjepa_wam.policy import WAMPolicy


class WorldActionTraining(StageModule):
    """Predictor + flow-matching action expert trained jointly.

    Args:
        action_dim: action dims.
        chunk: action-chunk length.
        expert: action-expert hyper-parameters.
        lambda_future: weight of the future-latent loss (1 in the paper; 0 = the no-future-loss control).
        euler_steps: Euler steps of the action sampler at inference.
        init_predictor_from: predictor-pretraining checkpoint whose predictor initializes this run.
        view_map: this run's camera name -> the pretraining run's camera name, for view embeddings on transfer
            (unmatched views keep their fresh initialization).
        blind: zero every visual latent (the blind control of ``make demo-blind``).
        **kwargs: :class:`StageModule` arguments.
    """

    stage = "world_action"

    def __init__(
        self,
        action_dim: int = 7,
        chunk: int = 32,
        expert: ActionExpertConfig | None = None,
        lambda_future: float = 1.0,
        euler_steps: int = 10,
        init_predictor_from: str | None = None,
        view_map: dict[str, str] | None = None,
        blind: bool = False,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.model = WorldActionModel(
            self.encoder_contract.dim, self.text_dim, self.hparams.state_dim, action_dim, chunk,
            self.geometry, self.predictor_cfg, expert or ActionExpertConfig(),
        )
        if init_predictor_from:
            self.init_predictor_from(init_predictor_from)

    # -- transfer ---------------------------------------------------------------------------------
    def init_predictor_from(self, path: str) -> dict[str, list[str]]:
        """Load the predictor of a predictor-pretraining checkpoint; the expert stays fresh.  Returns a report."""
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        meta = ckpt.get(CKPT_KEY) or {}
        if meta.get("stage") != "predictor_pretraining":
            raise ValueError(f"{path}: expected a predictor_pretraining checkpoint, found stage {meta.get('stage')!r}")
        if meta["encoder"]["name"] != self.hparams.encoder:
            raise ValueError(
                f"{path}: predictor was pretrained on encoder {meta['encoder']['name']!r}, this run uses "
                f"{self.hparams.encoder!r}: the latent spaces differ"
            )
        src = {k.removeprefix("predictor."): v for k, v in ckpt["state_dict"].items() if k.startswith("predictor.")}
        dst = self.model.predictor.state_dict()
        view_map = self.hparams.view_map or {}
        src_views = meta.get("views") or []
        view_rows, fresh_views = [], []
        for i, name in enumerate(self.views):
            source = view_map.get(name, name)
            if source in src_views:
                view_rows.append((i, src_views.index(source)))
            else:
                fresh_views.append(name)
        mismatched = [k for k in src if k != "view_embed" and k in dst and src[k].shape != dst[k].shape]
        missing = [k for k in dst if k not in src]
        if mismatched or missing:
            raise ValueError(f"{path}: predictor does not fit this model: mismatched shapes {mismatched}, missing {missing}")
        new_state = {k: src[k] for k in dst if k != "view_embed"}
        view_embed = dst["view_embed"].clone()
        for i, j in view_rows:
            view_embed[i] = src["view_embed"][j]
        new_state["view_embed"] = view_embed
        self.model.predictor.load_state_dict(new_state, strict=True)
        report = {
            "transferred": sorted(k for k in new_state if k != "view_embed"),
            "views": [f"{self.views[i]}<-{src_views[j]}" for i, j in view_rows],
            "fresh_views": fresh_views,
        }
        msg = (f"initialized predictor from {path}: {len(report['transferred'])} tensors, views {report['views']}, "
               f"fresh views {fresh_views}; action expert freshly initialized")
        rank_zero_info(msg)
        self.transfer_report = {**report, "message": msg}
        return report

    def on_fit_start(self) -> None:
        super().on_fit_start()
        report = getattr(self, "transfer_report", None)
        if report and self.logger is not None and hasattr(self.logger.experiment, "add_text"):
            self.logger.experiment.add_text("transfer", report["message"], global_step=self.global_step)

    # -- steps ------------------------------------------------------------------------------------
    def latents(self, batch: dict) -> dict:
        batch = super().latents(batch)
        if self.hparams.blind:
            batch[K.CONTEXT_LATENTS] = torch.zeros_like(batch[K.CONTEXT_LATENTS])
            batch[K.TARGET_LATENTS] = torch.zeros_like(batch[K.TARGET_LATENTS])
        return batch

    def _step(self, batch: dict, split: str) -> torch.Tensor:
        batch = self.latents(batch)
        losses = self.model.loss(batch, self.hparams.lambda_future, generator=self.step_generator())
        on_step = split == "train"
        bs = batch[K.STATE].shape[0]
        for name, value in ((K.LOSS_ACTION, losses.action), (K.LOSS_FUTURE, losses.future), (K.LOSS_TOTAL, losses.total)):
            self.log(f"{split}/{name}", value, on_step=on_step, on_epoch=not on_step, batch_size=bs,
                     prog_bar=name == K.LOSS_TOTAL, sync_dist=True)
        self.log_future_metrics(split, losses.future_pred_BND, batch.get(K.TARGET_LATENTS))
        if losses.future_pred_BND is not None:
            self.last_future = (losses.future_pred_BND.detach(), batch[K.TARGET_LATENTS].detach())
        return losses.total

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """Normalized action chunks (B, K, A) per sample id."""
        batch = self.latents(batch)
        actions = self.model.predict_actions(
            batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE],
            steps=self.hparams.euler_steps,
        )
        return {K.SAMPLE_ID: batch.get(K.SAMPLE_ID), K.ACTIONS: actions}

    def rollout_policy(self, noise_seed: int | None = 0):
        """The trainer-side policy for simulator rollouts (``vjepa_wam.policy.WAMPolicy``; ``noise_seed`` seeds its
        per-episode flow noise, None: torch's global generator)."""
        return WAMPolicy.from_module(self, noise_seed=noise_seed)


def load_rollout_policy(path: str, device: str = "cpu", noise_seed: int | None = 0) -> WAMPolicy:
    """The rollout policy of a :class:`WorldActionTraining` checkpoint, in eval mode on ``device``
    (``noise_seed`` as in :meth:`WorldActionTraining.rollout_policy`)."""
    module = WorldActionTraining.load_from_checkpoint(path, map_location=device)
    return WAMPolicy(module.eval(), device, noise_seed)
