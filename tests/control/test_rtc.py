"""Real-time chunking on the tiny world-action model: plain sampling at d = 0 without guidance, an exact frozen
prefix, a pull towards the running plan over the overlap, the paper's weights and guidance clip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests.models.tiny import ACTION_DIM, CHUNK, randomize_zero_inits, tiny_batch, tiny_wam
from vjepa_wam.core import constants as K
from vjepa_wam.control import ActionPrefix
from vjepa_wam.control.rtc import guidance_weight, prefix_weights, rtc_sample, stack_prefixes


@pytest.fixture(scope="module")
def decision():
    model = tiny_wam()
    randomize_zero_inits(model, std=0.2)
    model.eval()
    batch = tiny_batch(model)
    args = (batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])
    noise = torch.randn(3, CHUNK, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    return model, args, noise


def targets(prefixes):
    return stack_prefixes(prefixes, CHUNK, lambda a: a)


def plan(seed: int, steps: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.8, 0.8, (steps, ACTION_DIM)).astype(np.float32)


def test_rtc_at_zero_delay_without_guidance_is_plain_sampling(decision):
    model, args, noise = decision
    plain = model.predict_actions(*args, steps=10, noise_BKA=noise)
    prefixes = [ActionPrefix(plan(b, CHUNK - 4), frozen_steps=0, max_guidance=0.0) for b in range(3)]
    guided = rtc_sample(model.velocity_fn(*args), noise, *targets(prefixes), steps=10)
    torch.testing.assert_close(guided, plain, rtol=0, atol=0)  # bit for bit
    mixed = rtc_sample(model.velocity_fn(*args), noise, *targets([None, prefixes[1], None]), steps=10)
    torch.testing.assert_close(mixed, plain, rtol=0, atol=0)  # rows without a prefix are never guided


def test_rtc_reproduces_its_frozen_prefix_exactly_and_pulls_the_overlap(decision):
    model, args, noise = decision
    overlap, frozen = CHUNK - 2, 3
    prefixes = [ActionPrefix(plan(b, overlap), frozen_steps=frozen, max_guidance=5.0) for b in range(3)]
    target, weights, hold, beta = targets(prefixes)
    guided = rtc_sample(model.velocity_fn(*args), noise, target, weights, hold, beta, steps=10)
    torch.testing.assert_close(guided[:, :frozen], target[:, :frozen], rtol=0, atol=0)
    plain = model.predict_actions(*args, steps=10, noise_BKA=noise)
    soft = slice(frozen, overlap)
    error_guided = (guided[:, soft] - target[:, soft]).abs().mean()
    error_plain = (plain[:, soft] - target[:, soft]).abs().mean()
    assert error_guided < 0.7 * error_plain  # the overlap is pulled towards the running plan
    unguided = [ActionPrefix(p.actions_PA, frozen, 0.0) for p in prefixes]  # the hard mask alone
    masked = rtc_sample(model.velocity_fn(*args), noise, *targets(unguided), steps=10)
    torch.testing.assert_close(masked[:, :frozen], target[:, :frozen], rtol=0, atol=0)
    assert (masked[:, soft] - target[:, soft]).abs().mean() > error_guided


def test_rtc_weights_follow_the_papers_exponential_schedule():
    d, overlap, k = 2, 10, 16
    w = prefix_weights(d, overlap, k)
    assert w[:d].tolist() == [1.0, 1.0] and w[overlap:].abs().sum() == 0
    for i in range(d, overlap):
        c = (overlap - i) / (overlap - d + 1)
        assert w[i].item() == pytest.approx(c * (math.exp(c) - 1) / (math.e - 1), rel=1e-6)
    assert torch.all(w[d:overlap].diff() < 0) and 0 < w[overlap - 1] < w[d] < 1
    with pytest.raises(ValueError, match="0 <= frozen"):
        prefix_weights(5, 4, 16)


def test_rtc_guidance_weight_is_clipped_at_beta():
    beta = torch.tensor([5.0, 0.5])
    assert guidance_weight(0.0, beta).tolist() == [5.0, 0.5]  # (1 - tau) / tau is infinite at tau = 0
    tau = 0.9
    expected = (1 - tau) / tau * (tau**2 + (1 - tau) ** 2) / (1 - tau) ** 2
    assert guidance_weight(tau, beta).tolist() == pytest.approx([min(5.0, expected), 0.5])


def test_rtc_bad_prefixes_are_refused():
    with pytest.raises(ValueError, match="expected \\(P, A\\) with 0 <= frozen_steps <= P"):
        ActionPrefix(np.zeros((3, ACTION_DIM)), frozen_steps=4, max_guidance=1.0)
    with pytest.raises(ValueError, match="an RTC prefix of shape \\(20, 7\\) for chunks of 8 x 7"):
        targets([ActionPrefix(np.zeros((20, ACTION_DIM)), 2, 1.0)])
