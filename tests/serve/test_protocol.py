"""openpi's msgpack-numpy framing, the observation checks and the per-connection past-frame history."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.serve.protocol import (
    FrameHistory,
    ObservationSpec,
    control_message,
    default_image_keys,
    pad_to_square,
    packb,
    unpackb,
)


def test_framing_is_openpis_wire_format():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(packb({"a": array, "s": np.int64(7), "t": "text"}))  # no hook: the maps on the wire
    assert raw["a"] == {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 7, b"dtype": "<i8"} and raw["t"] == "text"
    back = unpackb(packb({"a": array, "u": np.zeros((4, 4, 3), np.uint8), "s": np.float32(0.5)}))
    np.testing.assert_array_equal(back["a"], array)
    assert back["u"].dtype == np.uint8 and back["u"].shape == (4, 4, 3) and back["s"] == np.float32(0.5)
    with pytest.raises(ValueError, match="object, void and complex"):
        packb({"bad": np.array([object()])})


def spec(**kw) -> ObservationSpec:
    return ObservationSpec(["agentview", "wrist"], state_dim=8, chunk=16, action_dim=7, **kw)


def obs(**changes) -> dict:
    rng = np.random.default_rng(0)
    base = {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": np.zeros(8, np.float32), "prompt": "open the drawer"}
    return {k: v for k, v in {**base, **changes}.items() if v is not None}


def test_keys_default_to_openpis_and_remap():
    assert default_image_keys(["a", "b", "c"]) == {"a": "observation/image", "b": "observation/wrist_image",
                                                   "c": "observation/c"}
    remapped = spec(image_keys={"wrist": "cam/wrist"}, state_key="proprio")
    assert remapped.required_keys == ["observation/image", "cam/wrist", "proprio", "prompt"]
    assert remapped.past_keys == {"agentview": "observation/image_past", "wrist": "cam/wrist_past"}
    with pytest.raises(ValueError, match=r"views \['head'\]"):
        spec(image_keys={"head": "x"})


@pytest.mark.parametrize("changes, message", [
    ({"observation/state": None}, r"observation lacks \['observation/state'\]"),
    ({"observation/state": np.zeros(7)}, r"'observation/state' must hold 8 numbers, got shape \(7,\)"),
    ({"observation/state": "x"}, "'observation/state' must be a vector of numbers, got not numeric"),
    ({"observation/state": np.full(8, np.nan)}, "non-finite"),
    ({"observation/image": np.zeros((224, 224, 3), np.float32)}, "must be a \\(H, W, 3\\) uint8 image, got float32"),
    ({"observation/image": np.zeros((3, 224, 224), np.uint8)}, r"got uint8 \(3, 224, 224\)"),
    ({"prompt": 3}, "'prompt' must be a str"),
    ({"noise": np.zeros((16, 6), np.float32)}, r"'noise' must be a float array of shape \(16, 7\)"),
    ({"step": -1}, "'step' must be a control-step count"),
    ({"observation/image_past": np.zeros((96, 96, 3), np.uint8)}, r"'observation/image_past' is \(96, 96, 3\)"),
])  # fmt: skip
def test_bad_observations_name_the_key(changes, message):
    with pytest.raises(ValueError, match=message):
        spec().parse(obs(**changes))


def test_a_good_observation_is_the_one_request_type():
    parsed = spec().parse(obs(step=np.int64(3), noise=np.ones((16, 7))))
    assert isinstance(parsed, PolicyRequest) and parsed.instruction == "open the drawer"
    assert set(parsed.frames) == {"agentview", "wrist"} and parsed.past("agentview") is None
    assert parsed.current("wrist").shape == (224, 224, 3)
    assert parsed.state.dtype == np.float32 and parsed.step == 3 and parsed.noise.dtype == np.float32
    with_past = spec().parse(obs(**{"observation/image_past": np.zeros((224, 224, 3), np.uint8)}))
    assert with_past.frames["agentview"].shape == (2, 224, 224, 3) and not with_past.past("agentview").any()


def frame(value: int) -> dict[str, np.ndarray]:
    return {"v": np.full((2, 2, 3), value, np.uint8)}


def test_history_serves_the_frame_past_offset_steps_back():
    history = FrameHistory(past_offset=4, call_stride=4)
    assert history.past(frame(0), 0, "p")["v"][0, 0, 0] == 0  # the episode's first frame
    assert history.past(frame(1), 1, "p")["v"][0, 0, 0] == 0  # not yet 4 steps old: the first frame
    for step in range(2, 9):
        history.past(frame(step), step, "p")
    assert history.past(frame(9), 9, "p")["v"][0, 0, 0] == 5
    assert len(history._frames) <= 6  # older frames are dropped
    assert history.past(frame(20), 0, "p")["v"][0, 0, 0] == 20  # step 0 again: a new episode
    stride = FrameHistory(past_offset=4, call_stride=5)  # a client sending no step, one call every 5 steps
    assert [stride.past(frame(i), None, "p")["v"][0, 0, 0] for i in range(4)] == [0, 0, 1, 2]
    assert stride.past(frame(7), None, "another prompt")["v"][0, 0, 0] == 7  # a new prompt: a new episode


@pytest.mark.parametrize("changes, message", [
    ({"observation/image": np.zeros((0, 0, 3), np.uint8)}, r"'observation/image' is 0 x 0: each side must be 1 to"),
    ({"observation/wrist_image": np.zeros((4097, 8, 3), np.uint8)}, r"is 4097 x 8: each side must be 1 to 4096"),
    ({"noise": np.full((16, 7), np.nan, np.float32)}, r"'noise' holds non-finite values"),
    ({"noise": np.full((16, 7), np.inf, np.float64)}, r"'noise' holds non-finite values"),
    ({"reset": 1}, r"'reset' / 'episode_start' must be a bool"),
    ({"replan_steps": 0}, r"'replan_steps' must be a number of control steps >= 1, got 0"),
    ({"prompt": ""}, r"'prompt' must be a str \(not empty\)"),
])  # fmt: skip
def test_what_could_crash_a_batch_is_refused_before_it(changes, message):
    with pytest.raises(ValueError, match=message):
        spec().parse(obs(**changes))


def test_episode_start_and_stride_fields():
    parsed = spec().parse(obs(reset=True, replan_steps=np.int64(5)))
    assert parsed.first and parsed.stride == 5
    assert not spec().parse(obs()).first and spec().parse(obs(episode_start=True)).first
    assert control_message({"reset": True}) == "started" and control_message({"episode_start": True}) == "started"
    assert control_message({"episode_end": True}) == "ended" and control_message({"replan_steps": 5}) is None
    assert control_message(obs(reset=True)) is None  # an observation, not a control message
    with pytest.raises(ValueError, match="'episode_end' must be a bool"):
        control_message({"episode_end": "yes"})
    history = FrameHistory(past_offset=4, call_stride=4)
    history.past(frame(1), None, "p")
    history.reset()
    assert history.past(frame(2), None, "p")["v"][0, 0, 0] == 2  # the same prompt, yet a new episode


def test_pad_to_square_keeps_the_aspect_ratio():
    wide = np.full((2, 6, 3), 7, np.uint8)
    square = pad_to_square(wide)
    assert square.shape == (6, 6, 3) and (square[2:4] == 7).all() and not square[:2].any() and not square[4:].any()
    assert pad_to_square(square) is square
