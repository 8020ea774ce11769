"""Conditional flow matching for action chunks (paper Eq. 5 and 8, docs/reference.md "Flow matching").

    a_tau = (1 - tau) * noise + tau * action        (tau = 0 is noise, tau = 1 the clean chunk)
    target velocity = action - noise
    tau: s ~ Beta(1.5, 1.0), s = min(s, 0.999), tau = (0.999 - s) / 0.999   (dense near noise)

Inference integrates the velocity with Euler steps from tau = 0 to 1 (10 steps, dt = 0.1).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

TAU_MAX = 0.999


def sample_tau(batch: int, device: torch.device | str, generator: torch.Generator | None = None) -> torch.Tensor:
    """Flow times (B,) with the reference's Beta(1.5, 1) schedule."""
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
    if generator is None:
        s = beta.sample((batch,))
    else:  # Beta via two Gammas is not generator-aware; use inverse-CDF of Beta(1.5, 1): F(s) = s^1.5
        s = torch.rand(batch, generator=generator, device=generator.device) ** (1.0 / 1.5)
    s = s.clamp(max=TAU_MAX)
    return ((TAU_MAX - s) / TAU_MAX).to(device)


def interpolate(action_BKA: torch.Tensor, noise_BKA: torch.Tensor, tau_B: torch.Tensor) -> torch.Tensor:
    """a_tau = (1 - tau) noise + tau action."""
    tau = tau_B.to(action_BKA.dtype)[:, None, None]
    return (1 - tau) * noise_BKA + tau * action_BKA


def masked_mse(pred_BKA: torch.Tensor, target_BKA: torch.Tensor, mask_BKA: torch.Tensor | None) -> torch.Tensor:
    """Mean squared error over the valid (non-padded) chunk steps and action dims."""
    err = (pred_BKA.float() - target_BKA.float()) ** 2
    if mask_BKA is None:
        return err.mean()
    m = mask_BKA.to(err.dtype)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def flow_time(step: int, steps: int, batch: int, device: torch.device | str | None = None) -> torch.Tensor:
    """tau_B (B,) of Euler step ``step``: ``step / steps`` (step * dt with dt = 1 / steps, in fp32)."""
    return torch.full((batch,), step * (1.0 / steps), device=device, dtype=torch.float32)


def euler_sample(
    velocity: Callable[[torch.Tensor, int], torch.Tensor], noise_BKA: torch.Tensor, steps: int = 10
) -> torch.Tensor:
    """Integrate ``velocity(a_tau, i)`` (at tau_i = ``flow_time(i, steps)``) from tau = 0 (noise) to 1 with ``steps``
    Euler steps; the step index lets a sampler read what it precomputed for the fixed schedule."""
    x, dt = noise_BKA, 1.0 / steps
    for i in range(steps):
        x = x + dt * velocity(x, i)
    return x
