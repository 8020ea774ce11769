"""EpisodeNoise: the policy's flow noise depends on the episode and the seed, never on batching or order."""

from __future__ import annotations

import torch

from vjepa_wam.policy import EpisodeNoise


def test_an_episode_gets_the_same_noise_in_any_batch_and_order():
    shape = (16, 7)
    alone = EpisodeNoise(0, shape)
    a1, a2 = alone.draw(["demo/red/1"])[0], alone.draw(["demo/red/1"])[0]  # its first and second chunk
    batched = EpisodeNoise(0, shape)
    first = batched.draw(["demo/green/2", "demo/red/1"])
    second = batched.draw(["demo/red/1"])
    assert first.shape == (2, *shape)
    torch.testing.assert_close(first[1], a1)
    torch.testing.assert_close(second[0], a2)
    assert not torch.equal(a1, a2)  # each chunk of an episode gets new noise
    assert not torch.equal(first[0], first[1])  # ... and so does each episode


def test_another_seed_re_rolls_every_episode():
    one, other = EpisodeNoise(0, (4, 2)), EpisodeNoise(1, (4, 2))
    assert one.episode_seed("demo/red/1") != other.episode_seed("demo/red/1")
    assert not torch.equal(one.draw(["demo/red/1"]), other.draw(["demo/red/1"]))
    assert EpisodeNoise(0, (4, 2)).episode_seed("demo/red/1") == one.episode_seed("demo/red/1")  # no salted hash
