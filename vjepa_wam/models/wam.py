"""WorldActionModel: the future predictor and the action expert composed (paper Sec. 3.3).

``loss(batch)`` returns L_action (masked flow-matching MSE, Eq. 10), L_future (L1 to the layer-normed
targets, Eq. 9) and the total L_action + lambda_future * L_future (Eq. 11).  ``predict_actions`` is
imagine-then-act: one predictor pass builds the context interface, which is cached while 10 Euler steps
evaluate only the expert.

Shape letters as in ``vjepa_wam/constants.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import nn

from vjepa_wam import constants as K
from vjepa_wam.models.action_expert import ActionExpert, ActionExpertConfig
from vjepa_wam.models.flow import euler_sample, interpolate, masked_mse, sample_tau
from vjepa_wam.models.predictor import FuturePredictor, PredictorConfig, TokenGeometry


class WAMLosses(NamedTuple):
    action: torch.Tensor
    future: torch.Tensor  # zero when the predictor has no future queries
    total: torch.Tensor
    future_pred_BND: torch.Tensor | None  # for logging (cosine similarity, latent maps)


def future_l1(pred_BND: torch.Tensor, target_BND: torch.Tensor) -> torch.Tensor:
    """Paper Eq. 9: mean L1 between predicted and (layer-normed) target future latents."""
    return (pred_BND.float() - target_BND.float()).abs().mean()


class WorldActionModel(nn.Module):
    """Predictor + action expert, each with its own text/state conditioning projection.

    Args:
        enc_dim: frozen visual encoder width (reaches the predictor through its projections only).
        text_dim: text encoder width (4096 for T5-XXL).
        state_dim: proprioceptive state dims.
        action_dim: action dims.
        chunk: action chunk length.
        geometry: latent token layout.
        predictor: predictor hyper-parameters.
        expert: action-expert hyper-parameters.
    """

    def __init__(
        self,
        enc_dim: int,
        text_dim: int,
        state_dim: int,
        action_dim: int,
        chunk: int,
        geometry: TokenGeometry,
        predictor: PredictorConfig,
        expert: ActionExpertConfig,
    ) -> None:
        super().__init__()
        if predictor.depth != expert.depth or (predictor.heads, predictor.head_dim) != (expert.heads, expert.head_dim):
            raise ValueError(
                "predictor and action expert must have the same depth, heads and head dim (layer-wise interface): "
                f"predictor depth={predictor.depth} heads={predictor.heads}x{predictor.head_dim}, "
                f"expert depth={expert.depth} heads={expert.heads}x{expert.head_dim}"
            )
        self.geometry = geometry
        self.predictor = FuturePredictor(enc_dim, text_dim, state_dim, geometry, predictor)
        self.expert = ActionExpert(action_dim, chunk, text_dim, state_dim, expert)

    def loss(
        self, batch: dict, lambda_future: float = 1.0, generator: torch.Generator | None = None
    ) -> WAMLosses:
        """Joint objective on a batch with the keys of ``constants.BATCH_KEYS_LATENT + BATCH_KEYS_ACTION``."""
        pred = self.predictor(batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])
        actions, mask = batch[K.ACTIONS], batch[K.ACTION_MASK]
        b = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        tau = sample_tau(b, actions.device, generator)
        cond = self.expert.condition_tokens(batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])
        velocity = self.expert(interpolate(actions, noise, tau), tau, pred.interface, cond, mask)
        l_action = masked_mse(velocity, actions - noise, mask)
        if pred.future_BND is None:
            l_future = torch.zeros((), device=actions.device)
        else:
            l_future = future_l1(pred.future_BND, batch[K.TARGET_LATENTS])
        return WAMLosses(l_action, l_future, l_action + lambda_future * l_future, pred.future_BND)

    def velocity_fn(
        self,
        context_BND: torch.Tensor,
        text_BLE: torch.Tensor,
        text_mask_BL: torch.Tensor,
        state_BS: torch.Tensor,
        cached: bool = True,
    ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """The expert's velocity ``v(a_tau_BKA, tau_B)`` of one decision: the function ``predict_actions``
        integrates, for guided samplers (``vjepa_wam.control.rtc``).  The predictor's interface and the condition
        tokens are computed once, without gradients (``cached=False``: the interface at every call); the velocity
        is differentiable in ``a_tau`` when called with gradients enabled.
        """

        def interface():
            with torch.no_grad():
                return self.predictor(context_BND, text_BLE, text_mask_BL, state_BS).interface

        with torch.no_grad():
            cond = self.expert.condition_tokens(text_BLE, text_mask_BL, state_BS)
        cache = interface() if cached else None
        return lambda x, tau: self.expert(x, tau, cache or interface(), cond)

    @torch.no_grad()
    def predict_actions(
        self,
        context_BND: torch.Tensor,
        text_BLE: torch.Tensor,
        text_mask_BL: torch.Tensor,
        state_BS: torch.Tensor,
        steps: int = 10,
        noise_BKA: torch.Tensor | None = None,
        cached: bool = True,
    ) -> torch.Tensor:
        """Imagine-then-act: normalized action chunk (B, K, A).

        ``cached=False`` is the naive reference sampler that reruns the predictor at every Euler step.
        """
        b = context_BND.shape[0]
        if noise_BKA is None:
            noise_BKA = torch.randn(b, self.expert.chunk, self.expert.action_dim, device=context_BND.device)
        velocity = self.velocity_fn(context_BND, text_BLE, text_mask_BL, state_BS, cached)
        return euler_sample(velocity, noise_BKA, steps)
