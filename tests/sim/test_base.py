"""The shared episode loop, the registry and the worker wire format, on the pure-numpy CountingEnv."""

from __future__ import annotations

import numpy as np
import pytest

from vjepa_wam.sim.base import EnvSpec, EpisodeSpec, make_env, quat_xyzw_to_axis_angle, register_env, run_episode
from vjepa_wam.sim.worker import decode, encode

from .fake_envs import TARGET, CountingEnv


class Recorder:
    """A policy function that returns a fixed chunk and keeps every request."""

    def __init__(self, chunk_KA: np.ndarray) -> None:
        self.chunk_KA, self.requests = chunk_KA, []

    def __call__(self, request):
        self.requests.append(request)
        return self.chunk_KA


def test_requests_carry_past_and_current_frames_and_only_needed_frames_render():
    env = CountingEnv(max_steps=12, exec_steps=4, past_offset=2)
    act = Recorder(np.zeros((6, 3)))
    outcome = run_episode(env, EpisodeSpec("e", "count", "a", seed=1), act)
    pairs = [tuple(int(r.frames["cam"][k, 0, 0, 0]) for k in (0, 1)) for r in act.requests]
    assert pairs == [(0, 0), (2, 4), (6, 8)]  # first past frame = first frame, then t - 2
    assert env.rendered == [0, 2, 4, 6, 8]  # nothing after the last decision
    assert act.requests[0].frames["cam"].shape == (2, 8, 8, 3) and act.requests[0].frames["cam"].dtype == np.uint8
    assert (outcome.success, outcome.steps, outcome.reason) == (False, 12, "max_steps")
    assert act.requests[1].state.dtype == np.float32 and act.requests[1].state[0] == 4


def test_a_past_offset_of_whole_chunks_reuses_earlier_decision_frames():
    env = CountingEnv(max_steps=12, exec_steps=2, past_offset=4)
    act = Recorder(np.zeros((4, 3)))
    run_episode(env, EpisodeSpec("e", "count", "a", seed=1), act)
    pairs = [tuple(int(r.frames["cam"][k, 0, 0, 0]) for k in (0, 1)) for r in act.requests]
    assert pairs == [(0, 0), (0, 2), (0, 4), (2, 6), (4, 8), (6, 10)]  # t - 4: the decision two chunks back
    assert env.rendered == [0, 2, 4, 6, 8, 10]  # each frame rendered once, for its own decision


def test_success_stops_the_episode_and_settling_uses_the_neutral_action():
    env = CountingEnv(settle_steps=3, success_at=5)
    outcome = run_episode(env, EpisodeSpec("e", "count", "a", seed=2), Recorder(np.full((4, 3), 0.3)))
    assert (outcome.success, outcome.steps, outcome.reason) == (True, 5, "")
    assert [a.tolist() for a in env.actions[:3]] == [[0.0, 0.0, -1.0]] * 3
    assert env.rendered[0] == 0 and -3 not in env.rendered  # only the last settling step rendered
    assert len(env.actions) == 3 + 5


def test_gripper_is_binarized_and_other_dims_untouched():
    env = CountingEnv(max_steps=4, exec_steps=4)
    run_episode(env, EpisodeSpec("e", "count", "a", seed=1), Recorder(np.array([[0.25, -0.5, g] for g in
                                                                                (0.3, -0.2, 0.0, 0.9)])))
    assert [a[2] for a in env.actions] == [1.0, -1.0, -1.0, 1.0]
    assert all(a[0] == 0.25 and a[1] == -0.5 for a in env.actions)


def test_short_or_wrong_chunks_raise_naming_the_shape():
    env = CountingEnv(exec_steps=4)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        run_episode(env, EpisodeSpec("e", "count", "a", seed=1), Recorder(np.zeros((2, 3))))
    with pytest.raises(ValueError, match="non-finite"):
        run_episode(env, EpisodeSpec("e", "count", "a", seed=1), Recorder(np.full((4, 3), np.nan)))


def test_video_records_every_stride_frame():
    env = CountingEnv(max_steps=8, exec_steps=4, past_offset=2)
    outcome = run_episode(env, EpisodeSpec("e", "count", "a", seed=1), Recorder(np.zeros((4, 3))), record_video=True,
                          video_stride=2)
    assert outcome.video_THWC is not None and outcome.video_THWC[:, 0, 0, 0].tolist() == [0, 2, 4, 6, 8]


def test_env_spec_validation():
    with pytest.raises(ValueError, match="past_offset"):
        EnvSpec(cameras=("c",), image_size=8, model_size=8, state_dim=1, action_dim=1, max_steps=4, exec_steps=2,
                past_offset=3)  # more than a chunk, not a whole number of chunks
    with pytest.raises(ValueError, match="settle_action"):
        EnvSpec(cameras=("c",), image_size=8, model_size=8, state_dim=1, action_dim=2, max_steps=4, exec_steps=2,
                past_offset=1, settle_steps=2, settle_action=(0.0,))


def test_registry_suggests_close_names_and_rejects_duplicates():
    with pytest.raises(ValueError, match="libero_spatial"):
        make_env("libero_spatail")
    with pytest.raises(ValueError, match="already registered"):
        register_env("demo", "x.y:Z")
    assert isinstance(make_env(TARGET, max_steps=3), CountingEnv)


def test_axis_angle_matches_robosuite():
    from robosuite.utils.transform_utils import quat2axisangle

    rng = np.random.default_rng(0)
    for quat in rng.normal(size=(20, 4)):
        quat /= np.linalg.norm(quat)
        np.testing.assert_allclose(quat_xyzw_to_axis_angle(quat), quat2axisangle(quat.copy()), atol=1e-6)
    assert np.all(quat_xyzw_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0])) == 0)


def test_wire_format_round_trips_without_pickled_numpy():
    message = {"frames": {"a": np.arange(24, dtype=np.uint8).reshape(2, 3, 4)}, "state": np.ones(3, np.float32),
               "n": np.int64(3), "nested": [np.zeros((0, 2)), "text", None, True]}
    payload = encode(message)
    assert b"numpy" not in payload  # builtins only: safe across interpreters and numpy versions
    back = decode(payload[8:])
    assert back["frames"]["a"].dtype == np.uint8 and back["frames"]["a"].tolist() == message["frames"]["a"].tolist()
    assert back["state"].dtype == np.float32 and back["n"] == 3 and back["nested"][0].shape == (0, 2)
    assert back["nested"][1:] == ["text", None, True]
