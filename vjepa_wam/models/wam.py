"""WorldActionModel: the future predictor and the action expert composed (paper Sec. 3.3).

``loss(batch)`` returns L_action (masked flow-matching MSE, Eq. 8), L_future (L1 to the layer-normed
targets, Eq. 7) and the total L_action + lambda_future * L_future (Eq. 9).  ``predict_actions`` is
imagine-then-act: one predictor pass builds the context interface, which is cached while 10 Euler steps
evaluate only the expert.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import nn

from vjepa_wam.core import constants as K
from vjepa_wam.models.action_expert import ActionExpert, ActionExpertConfig
from vjepa_wam.models.cache import ActionContext, JointKV, PromptKV
from vjepa_wam.models.flow import euler_sample, flow_time, interpolate, masked_mse, sample_tau
from vjepa_wam.models.predictor import FuturePredictor, PredictorConfig, TokenGeometry


class WAMLosses(NamedTuple):
    action: torch.Tensor
    future: torch.Tensor  # zero when the predictor has no future queries
    total: torch.Tensor
    future_pred_BND: torch.Tensor | None  # for logging (cosine similarity, latent maps)


def future_l1(pred_BND: torch.Tensor, target_BND: torch.Tensor) -> torch.Tensor:
    """Paper Eq. 7: mean L1 between predicted and (layer-normed) target future latents."""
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
        cond = self.expert.condition_kv(self.expert.prompt_kv(batch[K.TEXT_TOKENS], batch[K.TEXT_MASK]), batch[K.STATE])
        velocity = self.expert(interpolate(actions, noise, tau), tau, pred.interface, cond, mask)
        l_action = masked_mse(velocity, actions - noise, mask)
        if pred.future_BND is None:
            l_future = torch.zeros((), device=actions.device)
        else:
            l_future = future_l1(pred.future_BND, batch[K.TARGET_LATENTS])
        return WAMLosses(l_action, l_future, l_action + lambda_future * l_future, pred.future_BND)

    def prompt_kv(self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None) -> PromptKV:
        """An instruction's text K/V for every predictor and expert layer (what a prompt cache keeps)."""
        return PromptKV(self.predictor.prompt_kv(text_BLE, text_mask_BL), self.expert.prompt_kv(text_BLE, text_mask_BL))

    def action_context(
        self, context_BND: torch.Tensor, state_BS: torch.Tensor, prompt: PromptKV, decode_future: bool = True
    ) -> ActionContext:
        """Imagine: one predictor pass and the expert's condition K/V, cached for every Euler step of a decision.

        Under ``torch.no_grad`` each layer's interface sits in a joint K/V buffer with room for the chunk's
        action K/V (:class:`JointKV`); ``decode_future=False`` skips the future head (``future_BND`` None).
        """
        pred = self.predictor.run(context_BND, self.predictor.condition_kv(prompt.predictor, state_BS), decode_future)
        chunk = None if torch.is_grad_enabled() else self.expert.chunk
        joint = [JointKV(k, v, chunk) for k, v in pred.interface]
        return ActionContext(joint, self.expert.condition_kv(prompt.expert, state_BS), pred.future_BND)

    def velocity_fn(
        self,
        context_BND: torch.Tensor,
        text_BLE: torch.Tensor,
        text_mask_BL: torch.Tensor,
        state_BS: torch.Tensor,
        cached: bool = True,
    ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """The expert's velocity ``v(a_tau_BKA, tau_B)`` of one decision: the function ``predict_actions``
        integrates, for guided samplers.  The context (:meth:`action_context`) is computed once, without gradients
        (``cached=False``: at every call, the naive sampler); the velocity is differentiable in ``a_tau``."""
        with torch.no_grad():
            prompt = self.prompt_kv(text_BLE, text_mask_BL)
            cache = self.action_context(context_BND, state_BS, prompt) if cached else None

        def velocity(noisy_BKA: torch.Tensor, tau_B: torch.Tensor) -> torch.Tensor:
            context = cache
            if context is None:
                with torch.no_grad():
                    context = self.action_context(context_BND, state_BS, prompt)
            return self.expert.velocity(noisy_BKA, self.expert.time_conditioning(tau_B), context)

        return velocity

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
        """Imagine-then-act: normalized action chunk (B, K, A), Euler steps of :meth:`velocity_fn`.

        ``cached=False`` is the naive reference sampler that reruns the predictor at every Euler step.
        """
        b = context_BND.shape[0]
        if noise_BKA is None:
            noise_BKA = torch.randn(b, self.expert.chunk, self.expert.action_dim, device=context_BND.device)
        velocity = self.velocity_fn(context_BND, text_BLE, text_mask_BL, state_BS, cached)
        return euler_sample(lambda x, i: velocity(x, flow_time(i, steps, b, x.device)), noise_BKA, steps)
