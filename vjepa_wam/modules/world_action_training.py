"""Stage 2: joint world-action training (paper Sec. 3.3): L_action + lambda_future * L_future.

Controls of paper Table 9 are config switches: ``predictor.future_queries: false`` (context-only) and
``lambda_future: 0`` (no future loss).  ``init_predictor_from`` (or ``--ckpt_path`` with a predictor-pretraining
checkpoint, see ``vjepa_wam/cli.py``) transfers a pretrained predictor with a fresh action expert.

Transfer across embodiments (paper: the DROID-pretrained predictor, 8-d state and two views, initializes the
RoboCasa-GR1 run, 29-d state and one view, and the real-robot run, 16-d state and four views): the predictor tensors
whose shape follows the robot (:data:`EMBODIMENT_TENSORS`: the state projection and the view embeddings) keep this
run's fresh initialization where the shapes differ, or always with ``reinit_embodiment``; view embeddings are matched
by camera name (``view_map``).  The transfer report lists what was copied and what was re-initialized.
"""

from __future__ import annotations

import torch
from lightning.pytorch.utilities import rank_zero_info

from vjepa_wam.core import constants as K
from vjepa_wam.core.checkpoint_file import read_checkpoint
from vjepa_wam.modules.base import CKPT_KEY, WAM_SECTION, StageModule
from vjepa_wam.policy import WAMPolicy
from vjepa_wam.core.settings import FLAG, Free, Range

#: predictor state-dict prefixes whose shape (or meaning) follows the embodiment: the state projection of the
#: condition sequence (LayerNorm + Linear over the state dims) and the per-camera view embeddings.
STATE_TENSORS = "condition.state."
VIEW_TENSOR = "view_embed"
EMBODIMENT_TENSORS = (STATE_TENSORS, VIEW_TENSOR)


class WorldActionTraining(StageModule):
    """Predictor + flow-matching action expert trained jointly.

    Args:
        lambda_future: weight of the future-latent loss (1 in the paper; 0 = the no-future-loss control).
        init_predictor_from: predictor-pretraining checkpoint whose predictor initializes this run.
        view_map: this run's camera name -> the pretraining run's camera name, for view embeddings on transfer
            (unmatched views keep their fresh initialization).
        reinit_embodiment: on transfer, re-initialize the state projection and the view embeddings of the views not
            named in ``view_map`` even where the shapes match (another robot whose state has the same width but
            other meanings); shapes that differ are always re-initialized.
        **kwargs: :class:`StageModule` arguments (``wam``: the model's settings, chunk, expert and Euler steps
            included).
    """

    stage = "world_action"
    SETTINGS = {
        "lambda_future": Range(lo=0, why="a loss weight: 1 in the paper, 0 turns the future loss off"),
        "init_predictor_from": Free("a checkpoint path: checked as a predictor_pretraining checkpoint"),
        "view_map": Free("camera name -> camera name: unmatched names keep their fresh initialization"),
        "reinit_embodiment": FLAG,
    }

    def __init__(
        self,
        lambda_future: float = 1.0,
        init_predictor_from: str | None = None,
        view_map: dict[str, str] | None = None,
        reinit_embodiment: bool = False,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)  # checks every argument against its declared range first
        self.model = self.wam.build_model()
        if init_predictor_from:
            self.init_predictor_from(init_predictor_from)

    # -- transfer ---------------------------------------------------------------------------------
    def init_predictor_from(
        self, path: str, field: str = "model.init_args.init_predictor_from"
    ) -> dict[str, list[str]]:
        """Load the predictor of a predictor-pretraining checkpoint; the expert stays fresh.  Returns a report.
        ``field`` names where the path came from in errors."""
        ckpt = read_checkpoint(path, field)
        meta = ckpt[CKPT_KEY]
        if meta.get("stage") != "predictor_pretraining":
            raise ValueError(f"{path}: expected a predictor_pretraining checkpoint, found stage {meta.get('stage')!r}")
        if meta["encoder"]["name"] != self.wam.encoder:
            raise ValueError(
                f"{path}: predictor was pretrained on encoder {meta['encoder']['name']!r}, this run uses "
                f"{WAM_SECTION}.encoder {self.wam.encoder!r}: the latent spaces differ"
            )
        src = {k.removeprefix("predictor."): v for k, v in ckpt["state_dict"].items() if k.startswith("predictor.")}
        dst = self.model.predictor.state_dict()
        embodiment = [k for k in dst if k.startswith(EMBODIMENT_TENSORS)]
        mismatched = [k for k in src if k in dst and k not in embodiment and src[k].shape != dst[k].shape]
        missing = [k for k in dst if k not in src]
        if mismatched or missing:
            raise ValueError(f"{path}: predictor does not fit this model ({WAM_SECTION}.predictor / encoder / "
                             f"text_encoder differ from the pretraining run's): mismatched shapes {mismatched}, "
                             f"missing {missing}")
        state_keys = [k for k in dst if k.startswith(STATE_TENSORS)]
        fresh_state = self.hparams.reinit_embodiment or any(src[k].shape != dst[k].shape for k in state_keys)
        new_state = {k: (dst[k] if k in state_keys and fresh_state else src[k]) for k in dst if k != VIEW_TENSOR}
        view_rows, fresh_views = self._match_views(meta.get("views") or [])
        view_embed = dst[VIEW_TENSOR].clone()
        for i, j in view_rows:
            view_embed[i] = src[VIEW_TENSOR][j]
        new_state[VIEW_TENSOR] = view_embed
        self.model.predictor.load_state_dict(new_state, strict=True)
        src_views = meta.get("views") or []
        report = {
            "transferred": sorted(k for k in new_state if k != VIEW_TENSOR and not (k in state_keys and fresh_state)),
            "reinitialized": (state_keys if fresh_state else []) + [f"{VIEW_TENSOR}[{v}]" for v in fresh_views],
            "views": [f"{self.views[i]}<-{src_views[j]}" for i, j in view_rows],
            "fresh_views": fresh_views,
        }
        state_note = (f"state projection re-initialized ({meta.get('state_dim', '?')}-d -> {self.wam.state_dim}-d)"
                      if fresh_state else "state projection transferred")
        msg = (f"initialized predictor from {path}: {len(report['transferred'])} tensors, views {report['views']}, "
               f"fresh views {fresh_views}, {state_note}; re-initialized {report['reinitialized']}; "
               "action expert freshly initialized")
        rank_zero_info(msg)
        self.transfer_report = {**report, "message": msg}
        return report

    def _match_views(self, src_views: list[str]) -> tuple[list[tuple[int, int]], list[str]]:
        """(this row, source row) per transferred view embedding, and the views left at their fresh init."""
        view_map = self.hparams.view_map or {}
        rows, fresh = [], []
        for i, name in enumerate(self.views):
            named = name in view_map
            source = view_map.get(name, name)
            if source in src_views and (named or not self.hparams.reinit_embodiment):
                rows.append((i, src_views.index(source)))
            else:
                fresh.append(name)
        return rows, fresh

    def check_data(self, dm) -> list[str]:
        problems = super().check_data(dm)
        if not problems and dm.action_dim != self.wam.action_dim:
            problems.append(f"{WAM_SECTION}.action_dim {self.wam.action_dim} but the dataset's actions are "
                            f"{dm.action_dim}-d ({dm.root}/manifest.json): set --{WAM_SECTION}.action_dim "
                            f"{dm.action_dim}")
        return problems

    def on_fit_start(self) -> None:
        super().on_fit_start()
        report = getattr(self, "transfer_report", None)
        if report and self.logger is not None and hasattr(self.logger.experiment, "add_text"):
            self.logger.experiment.add_text("transfer", report["message"], global_step=self.global_step)

    # -- steps ------------------------------------------------------------------------------------
    def latents(self, batch: dict) -> dict:
        batch = super().latents(batch)
        if self.wam.blind:
            batch[K.CONTEXT_LATENTS] = torch.zeros_like(batch[K.CONTEXT_LATENTS])
            batch[K.TARGET_LATENTS] = torch.zeros_like(batch[K.TARGET_LATENTS])
        return batch

    def _step(self, batch: dict, split: str) -> torch.Tensor:
        batch = self.latents(batch)
        losses = self.model.loss(batch, self.hparams.lambda_future, generator=self.step_generator())
        on_step = split == "train"
        bs = batch[K.STATE].shape[0]
        named = ((K.LOSS_ACTION, losses.action), (K.LOSS_FUTURE, losses.future), (K.LOSS_TOTAL, losses.total))
        for name, value in named:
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
            steps=self.wam.euler_steps,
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
    return WAMPolicy.from_module(module.eval(), noise_seed=noise_seed)
