"""The one request type: its wire form (openpi's keys, exactly as served before), every field's round trip, one
error naming the key, and a served field added without touching any transport."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from vjepa_wam.control.config import ActionPrefix
from vjepa_wam.policy.request import PolicyRequest, WireField, WireKeys
from vjepa_wam.serve.protocol import FrameHistory, ObservationSpec, packb, unpackb

VIEWS = ("agentview", "wrist")


def full_request(**changes) -> PolicyRequest:
    """A request with every field set to something other than its default."""
    rng = np.random.default_rng(0)
    base = dict(frames={v: rng.integers(0, 256, (2, 8, 6, 3), dtype=np.uint8) for v in VIEWS},
                state=rng.normal(size=8).astype(np.float32), instruction="open the drawer", episode_id="libero/t/3",
                prefix=ActionPrefix(rng.normal(size=(5, 7)), frozen_steps=2, max_guidance=5.0), first=True,
                noise=rng.normal(size=(16, 7)).astype(np.float32), step=12, stride=4)
    return PolicyRequest(**{**base, **changes})


def assert_same(a: PolicyRequest, b: PolicyRequest) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "frames":
            assert list(x) == list(y)
            for v in x:
                np.testing.assert_array_equal(x[v], y[v])
        elif f.name == "prefix":
            np.testing.assert_array_equal(x.actions_PA, y.actions_PA)
            assert (x.frozen_steps, x.max_guidance) == (y.frozen_steps, y.max_guidance)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y, f.name


def test_every_field_round_trips_over_openpis_framing():
    request = full_request()
    for f in dataclasses.fields(request):  # a field added later must be set here too, or this test fails
        value = getattr(request, f.name)
        assert value is not None and not (not isinstance(value, (np.ndarray, dict)) and value == f.default), f.name
    keys = WireKeys(VIEWS)
    back = PolicyRequest.from_dict(unpackb(packb(request.to_dict(keys))), keys)
    assert_same(request, back)


def test_the_wire_keys_are_openpis_and_todays():
    wire = full_request().to_dict(WireKeys(VIEWS))
    assert set(wire) == {"observation/image", "observation/wrist_image", "observation/image_past",
                         "observation/wrist_image_past", "observation/state", "prompt", "episode_id", "rtc_prefix",
                         "reset", "noise", "step", "replan_steps"}
    assert wire["prompt"] == "open the drawer" and wire["observation/state"].dtype == np.float32
    assert set(wire["rtc_prefix"]) == {"actions", "frozen_steps", "max_guidance"}
    minimal = PolicyRequest({v: np.zeros((4, 4, 3), np.uint8) for v in VIEWS}, np.zeros(8), "x").to_dict()
    assert set(minimal) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
    # an openpi client's dict, what its LIBERO example sends, is read as is
    raw = msgpack.unpackb(packb(minimal))  # the maps on the wire, no numpy hook
    assert raw["observation/image"][b"shape"] == [4, 4, 3] and raw["prompt"] == "x"


def test_current_only_frames_remapped_keys_and_views_by_position():
    keys = WireKeys(VIEWS, {"wrist": "cam/wrist"}, state="proprio", instruction="task")
    assert keys.required == ["observation/image", "cam/wrist", "proprio", "task"]
    request = full_request(frames={"a": np.ones((4, 5, 3), np.uint8), "b": np.zeros((4, 5, 3), np.uint8)})
    wire = request.to_dict(keys)  # cameras a, b are the views agentview, wrist by position
    assert "cam/wrist" in wire and "cam/wrist_past" not in wire and wire["task"] == "open the drawer"
    back = PolicyRequest.from_dict(wire, keys)
    assert back.frames["agentview"].shape == (4, 5, 3) and back.past("agentview") is None
    assert back.current("agentview").all() and not back.current("wrist").any()
    with pytest.raises(ValueError, match=r"has cameras \['a'\], the policy expects views \['agentview', 'wrist'\]"):
        full_request(frames={"a": np.ones((4, 5, 3), np.uint8)}).to_dict(keys)
    assert WireKeys.from_metadata({"views": list(VIEWS), "image_keys": keys.image_keys, "state_key": "proprio",
                                   "prompt_key": "task"}) == keys


@pytest.mark.parametrize("changes, message", [
    ({"prompt": None}, r"observation lacks \['prompt'\]"),
    ({"prompt": 3}, "'prompt' must be a str"),
    ({"observation/state": np.array(["a"])}, "'observation/state' must be a vector of numbers, got not numeric"),
    ({"observation/state": np.full(8, np.inf)}, "'observation/state' holds non-finite values"),
    ({"observation/image_past": np.zeros((3, 3, 3), np.uint8)}, r"'observation/image_past' is \(3, 3, 3\)"),
    ({"observation/wrist_image": np.zeros((8, 6), np.uint8)}, r"'observation/wrist_image' must be a \(H, W, 3\)"),
    ({"episode_id": 7}, "'episode_id' must be a str, got int"),
    ({"reset": "yes"}, "'reset' / 'episode_start' must be a bool"),
    ({"noise": np.zeros(16)}, r"'noise' must be a \(K, A\) float array"),
    ({"step": True}, "'step' must be a control-step count >= 0"),
    ({"replan_steps": 0}, "'replan_steps' must be a number of control steps >= 1"),
    ({"rtc_prefix": {"actions": np.zeros((4, 7))}}, "'rtc_prefix' must be"),
])  # fmt: skip
def test_a_malformed_message_is_one_error_naming_the_key(changes, message):
    wire = {**full_request().to_dict(WireKeys(VIEWS)), **changes}
    with pytest.raises(ValueError, match=message):
        PolicyRequest.from_dict({k: v for k, v in wire.items() if v is not None}, WireKeys(VIEWS))


@dataclass
class WithSpeed(PolicyRequest):
    """A served field added the documented way: one field and one row of ``OPTIONAL_FIELDS``."""

    speed: float = 1.0

    OPTIONAL_FIELDS = {**PolicyRequest.OPTIONAL_FIELDS,
                       "speed": WireField("speed", float, lambda m, k: float(m.get(k, 1.0)))}


def test_a_new_field_travels_through_the_wire_and_the_server_without_other_edits(monkeypatch):
    keys = WireKeys(VIEWS)
    request = WithSpeed(**{f.name: getattr(full_request(), f.name) for f in dataclasses.fields(PolicyRequest)},
                        speed=0.5)
    wire = unpackb(packb(request.to_dict(keys)))
    assert wire["speed"] == 0.5 and "speed" not in full_request().to_dict(keys)
    assert_same(request, WithSpeed.from_dict(wire, keys))
    # the server's checks and its frame history read the type, not the fields: no edit there either
    import vjepa_wam.serve.protocol as protocol

    monkeypatch.setattr(protocol, "PolicyRequest", WithSpeed)
    parsed = ObservationSpec(list(VIEWS), 8, 16, 7).parse(wire)
    assert isinstance(parsed, WithSpeed) and parsed.speed == 0.5

    from vjepa_wam.serve.server import PolicyServer

    class Bare:  # what PolicyServer._request reads of a policy
        views, past_offset = list(VIEWS), 4

    server = PolicyServer.__new__(PolicyServer)
    server.policy, server.spec = Bare(), ObservationSpec(list(VIEWS), 8, 16, 7)
    server.limits = type("L", (), {"resize": "stretch"})()
    served = server._request(wire, FrameHistory(4, 4), serial=1)
    assert served.speed == 0.5 and served.episode_id == "libero/t/3" and served.frames["wrist"].shape == (2, 8, 6, 3)
