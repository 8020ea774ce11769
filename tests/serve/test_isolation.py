"""What one bad client or file can do to a served policy: nothing to the others (in-process, no subprocess)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import socket

import numpy as np
import pytest
import torch

from tests.serve.test_policy import requests
from vjepa_wam.policy import WAMPolicy
from vjepa_wam.policy.policy_config import read_checkpoint
from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.serve.protocol import ObservationSpec
from vjepa_wam.serve.server import Batcher, PolicyServer, build_parser, check_arguments


@pytest.fixture(scope="module")
def policy(tiny_layout_checkpoint) -> WAMPolicy:
    return WAMPolicy.from_checkpoint(tiny_layout_checkpoint, noise_seed=None)


def observation(seed: int, **changes) -> PolicyRequest:
    (request,) = requests(1, seed=seed)
    noise = np.random.default_rng(seed).normal(size=(16, 7)).astype(np.float32)
    return request.replace(**{"noise": noise, **changes})


def test_a_failing_row_is_retried_alone_and_only_it_gets_the_error(policy):
    batcher = Batcher(policy, 4, 0.0)
    good = observation(0)
    alone = batcher.answer([good])[0]
    empty = {v: np.zeros((2, 0, 0, 3), np.uint8) for v in policy.views}  # what the checks refuse, forced in here
    nan_noise = np.full((16, 7), np.nan, np.float32)
    results = batcher.answer([good, observation(1, frames=empty), observation(2, noise=nan_noise)])
    np.testing.assert_allclose(results[0], alone, atol=0, rtol=0)  # decided alone after the batch failed
    assert isinstance(results[1], RuntimeError) and "greater than 0" in str(results[1])
    assert isinstance(results[2], FloatingPointError) and "not finite" in str(results[2])
    with pytest.raises(RuntimeError, match="greater than 0"):  # the failure the retry isolates is real
        batcher.infer([good, observation(1, frames=empty)])


def test_two_clients_in_one_batch_window_the_poisoned_one_alone_is_refused(policy):
    """A good and a bad observation reach the server together; the bad one is refused, the good one answered,
    and the good connection stays open for its next observation."""
    server = PolicyServer(policy, ObservationSpec(policy.views, 8, 16, 7), port=0)

    async def scenario():
        from websockets.asyncio.client import connect

        from vjepa_wam.serve.protocol import packb, unpackb

        ready = asyncio.get_running_loop().create_future()
        serving = asyncio.create_task(server.serve(ready))
        port = await ready
        rng = np.random.default_rng(0)
        good = {"observation/image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                "observation/wrist_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                "observation/state": np.zeros(8, np.float32), "prompt": "open the drawer"}
        bad = {**good, "observation/image": np.zeros((0, 0, 3), np.uint8)}
        async with connect(f"ws://127.0.0.1:{port}", max_size=None) as a, \
                connect(f"ws://127.0.0.1:{port}", max_size=None) as b:
            await a.recv(), await b.recv()  # metadata
            await asyncio.gather(a.send(packb(good)), b.send(packb(bad)))
            first, refusal = await asyncio.gather(a.recv(), b.recv())
            await a.send(packb(good))
            second = await a.recv()
        serving.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await serving
        return unpackb(first), refusal, unpackb(second)

    first, refusal, second = asyncio.run(scenario())
    assert first["actions"].shape == (16, 7) and np.isfinite(first["actions"]).all()
    assert refusal.startswith("ValueError: 'observation/image' is 0 x 0")
    assert second["actions"].shape == (16, 7)


def test_the_prompt_cache_is_bounded_least_recently_used_first(tiny_layout_checkpoint):
    policy = WAMPolicy.from_config(*read_checkpoint(tiny_layout_checkpoint), prompt_cache=2)
    for text in ("a", "b", "a", "c"):
        policy.prompt([text])
    assert list(policy._prompts) == ["a", "c"]
    with pytest.raises(ValueError, match="prompt_cache must be >= 1"):
        WAMPolicy.from_config(*read_checkpoint(tiny_layout_checkpoint), prompt_cache=0)


def test_checkpoints_are_read_without_running_code(tiny_layout_checkpoint, tmp_path):
    (tmp_path / "empty.ckpt").write_bytes(b"")
    (tmp_path / "garbage.ckpt").write_bytes(b"\x00not a checkpoint" * 10)
    ckpt = torch.load(tiny_layout_checkpoint, map_location="cpu", weights_only=True)  # itself needs no unpickling
    ckpt["hyper_parameters"]["namespace"] = argparse.Namespace(x=1)  # any object that would run code to rebuild
    torch.save(ckpt, tmp_path / "pickled.ckpt")
    for name, message in [("empty", "an empty file, not a checkpoint"),
                          ("garbage", "not a checkpoint written by `vjepa-wam fit`"),
                          ("pickled", r"holds objects no checkpoint of ours does \(argparse.Namespace objects.*"
                                      "vjepa-wam export")]:
        with pytest.raises(ValueError, match=message) as info:
            read_checkpoint(tmp_path / f"{name}.ckpt")
        assert "\n" not in str(info.value)  # one line


def test_bad_arguments_and_a_port_in_use_are_one_line(policy, tmp_path):
    parser = build_parser()
    for argv, message in [(["--model", str(tmp_path), "--port", "70000"], "--port must be 0 to 65535, got 70000"),
                          (["--model", str(tmp_path), "--max-batch", "0"], "--max-batch must be >= 1"),
                          (["--model", str(tmp_path / "none")], "no such folder")]:
        with pytest.raises((ValueError, FileNotFoundError), match=message):
            check_arguments(parser.parse_args(argv))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        server = PolicyServer(policy, ObservationSpec(policy.views, 8, 16, 7), port=taken.getsockname()[1])
        with pytest.raises(ValueError, match="cannot listen on 127.0.0.1:.*choose another --port") as info:
            asyncio.run(server.serve())
    assert "\n" not in str(info.value)


def test_the_server_draws_missing_noise_from_the_policys_episode_noise(tiny_layout_checkpoint):
    """A request without ``noise`` gets its episode's draw (the policy's EpisodeNoise): named by ``episode_id`` it
    equals the in-process policy of the same seed, chunk after chunk; unnamed, each connection episode has its own."""
    from vjepa_wam.policy.request import WireKeys
    from vjepa_wam.serve.protocol import FrameHistory

    local = WAMPolicy.from_checkpoint(tiny_layout_checkpoint, noise_seed=0)
    served = WAMPolicy.from_checkpoint(tiny_layout_checkpoint, noise_seed=0)
    server = PolicyServer(served, ObservationSpec(served.views, 8, 16, 7), port=0)
    keys, history = WireKeys(tuple(served.views)), FrameHistory(served.past_offset, 4)
    for round_ in range(2):  # the episode's first and second chunk
        (request,) = requests(1, seed=round_)
        request = request.replace(first=round_ == 0)
        remote = server.batcher.infer([server._request(request.to_dict(keys), history, serial=1)])[0]
        # measured: equal to ~1e-7 (the server preprocesses each request alone); the bound leaves room
        np.testing.assert_allclose(remote, local.act([request])[0], rtol=0, atol=1e-5)
    (request,) = requests(1)
    anonymous = request.replace(episode_id="").to_dict(keys)
    a = server._request(anonymous, FrameHistory(4, 4), serial=2)
    b = server._request({**anonymous, "reset": True}, FrameHistory(4, 4), serial=3)
    assert a.episode_id == "connection 2 episode 1" and b.episode_id == "connection 3 episode 1"
    first, other = server.batcher.infer([a, b])
    assert np.abs(first - other).max() > 1e-3  # two connections' episodes: two noise draws


def test_a_row_decided_again_after_its_batch_failed_keeps_its_noise_draw(tiny_layout_checkpoint):
    from vjepa_wam.control import ActionPrefix

    (request,) = requests(1)  # no noise of its own: the server draws its episode's
    expected = WAMPolicy.from_checkpoint(tiny_layout_checkpoint, noise_seed=0).act([request])[0]
    seeded = WAMPolicy.from_checkpoint(tiny_layout_checkpoint, noise_seed=0)
    wrong_plan = ActionPrefix(np.zeros((4, 3)), 0, 1.0)  # 3 action dims, not 7: fails after the noise is drawn
    good, bad = Batcher(seeded, 4, 0.0).answer([request, observation(1, prefix=wrong_plan)])
    assert isinstance(bad, Exception) and not isinstance(good, Exception)
    # the episode's first draw, not a second one: equal to rounding (the server preprocesses each row alone)
    np.testing.assert_allclose(good, expected, rtol=0, atol=1e-5)
