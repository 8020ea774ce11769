"""Real-time chunking (RTC; Black, Galliker and Levine, 2025, "Real-Time Execution of Action Chunking Flow
Policies"): the next chunk is sampled as an inpainting of the plan that runs while it is computed.

With chunk length K (``H`` in the paper), execution horizon s and inference delay d, a request sent s steps into
the running plan carries that plan's remaining P = K - s actions (:class:`~vjepa_wam.control.config.ActionPrefix`).
The new chunk's rows 0..d-1 are executed from the old plan before it arrives; rows d..P-1 overlap the old plan;
rows P.. are free.  Sampling follows the paper's Algorithm 1 on our flow (tau = 0 noise, tau = 1 actions, Euler
steps of ``vjepa_wam.models.flow.euler_sample``): at each step,

    a1_hat(x) = x + (1 - tau) v(x, tau)                       (the one-step estimate of the clean chunk)
    g = J^T [W * (y - a1_hat)]    (a vector-Jacobian product through the velocity model)
    v_guided = v + min(beta, (1 - tau) / tau * (tau^2 + (1 - tau)^2) / (1 - tau)^2) * g

with weights W (paper Eq. 5) 1 on rows < d, ``c (e^c - 1) / (e - 1)`` with ``c = (P - i) / (P - d + 1)`` on
rows d <= i < P, 0 after.  On top, the d frozen rows are held on the flow path of the prefix,
``x_i = (1 - tau) noise_i + tau y_i`` (a hard mask), so the returned chunk reproduces them exactly.

The sampler needs only ``velocity_fn(actions_BKA, tau_B) -> velocity_BKA`` over a cached context, the function
whose Euler integration is the policy's plain sampler.  Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch

from vjepa_wam.control.config import ActionPrefix
from vjepa_wam.models.flow import flow_time

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def prefix_weights(frozen: int, overlap: int, chunk: int) -> torch.Tensor:
    """(K,) guidance weights: 1 on the ``frozen`` rows, exponentially decaying to the end of the ``overlap``
    (paper Eq. 5), 0 on the free rows."""
    if not 0 <= frozen <= overlap <= chunk:
        raise ValueError(f"RTC needs 0 <= frozen ({frozen}) <= overlap ({overlap}) <= chunk ({chunk})")
    i = torch.arange(chunk, dtype=torch.float64)
    c = ((overlap - i) / (overlap - frozen + 1)).clamp(0.0, 1.0)
    weights = c * torch.expm1(c) / (math.e - 1.0)
    weights[:frozen] = 1.0
    weights[overlap:] = 0.0
    return weights.float()


def guidance_weight(tau: float, max_guidance: torch.Tensor) -> torch.Tensor:
    """min(beta, (1 - tau) / tau * r^-2), r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2); beta at tau = 0."""
    if tau <= 0.0:
        return max_guidance
    unclipped = (1.0 - tau) / tau * (tau**2 + (1.0 - tau) ** 2) / (1.0 - tau) ** 2
    return max_guidance.clamp(max=unclipped)


def stack_prefixes(
    prefixes: Sequence[ActionPrefix | None], chunk: int, normalize: Callable[[torch.Tensor], torch.Tensor],
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched RTC targets of a batch of requests (a row without a prefix gets zero weights: plain sampling).

    Returns (target_BKA normalized, weights_BK, frozen_BK bool, max_guidance_B).
    """
    rows = [p for p in prefixes if p is not None]
    if not rows:
        raise ValueError("stack_prefixes: no request carries a prefix")
    action_dim = rows[0].actions_PA.shape[1]
    target = torch.zeros(len(prefixes), chunk, action_dim)
    weights = torch.zeros(len(prefixes), chunk)
    frozen = torch.zeros(len(prefixes), chunk, dtype=torch.bool)
    beta = torch.zeros(len(prefixes))
    for b, p in enumerate(prefixes):
        if p is None:
            continue
        overlap = len(p.actions_PA)
        if overlap > chunk or p.actions_PA.shape[1] != action_dim:
            raise ValueError(f"request {b}: an RTC prefix of shape {p.actions_PA.shape} for chunks of {chunk} x "
                             f"{action_dim} actions")
        target[b, :overlap] = normalize(torch.from_numpy(np.asarray(p.actions_PA, dtype=np.float32)))
        weights[b] = prefix_weights(p.frozen_steps, overlap, chunk)
        frozen[b, : p.frozen_steps] = True
        beta[b] = p.max_guidance
    return target.to(device), weights.to(device), frozen.to(device), beta.to(device)


def rtc_sample(
    velocity_fn: VelocityFn,
    noise_BKA: torch.Tensor,
    target_BKA: torch.Tensor,
    weights_BK: torch.Tensor,
    frozen_BK: torch.Tensor,
    max_guidance_B: torch.Tensor,
    steps: int = 10,
) -> torch.Tensor:
    """Guided Euler sampling (module docstring); a (B, K, A) chunk whose frozen rows equal ``target_BKA``'s."""
    x, dt = noise_BKA, 1.0 / steps
    hold = frozen_BK[..., None]
    weights = weights_BK[..., None].to(noise_BKA.dtype)
    for i in range(steps):
        tau, tau_B = i * dt, flow_time(i, steps, x.shape[0], x.device)
        with torch.enable_grad():
            x_in = x.detach().requires_grad_(True)
            velocity = velocity_fn(x_in, tau_B)
            clean_hat = x_in + (1.0 - tau) * velocity
            (correction,) = torch.autograd.grad(clean_hat, x_in, grad_outputs=(target_BKA - clean_hat) * weights)
        scale = guidance_weight(tau, max_guidance_B).to(x.dtype)[:, None, None]
        x = x + dt * (velocity.detach() + scale * correction)
        next_tau = (i + 1) * dt if i + 1 < steps else 1.0
        x = torch.where(hold, (1.0 - next_tau) * noise_BKA + next_tau * target_BKA, x)
    return x
