"""openpi's policy protocol: msgpack-numpy framing, the checks a served policy adds to the one request type and
the per-connection frame history.

A received observation is a :class:`vjepa_wam.policy.request.PolicyRequest` in its wire form: its keys (the key
table :class:`~vjepa_wam.policy.request.WireKeys`) and the checks any policy needs are the request type's
(``PolicyRequest.from_dict``); :class:`ObservationSpec` adds those of the served model (state dims, noise shape,
image side).

Framing is openpi's ``openpi_client.msgpack_numpy`` format, byte for byte: a numpy array travels as the map
``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}``, a numpy scalar as
``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``; object, void and complex arrays are refused
(no pickle).  A client sends one packed observation dict per message and receives one packed result dict, or a
text frame holding an error message (then the server closes the connection, code 1011).

Observation keys (openpi's by default; :class:`ObservationSpec` remaps them):

* ``observation/image``: the model's first (third-person) view, (H, W, 3) uint8, any size (resized on the server
  to the encoder's input); ``observation/wrist_image``: the second (wrist) view; a third view and beyond:
  ``observation/<view name>``;
* ``observation/state``: the raw proprioceptive state (S,), ``prompt``: the instruction (str);
* the past frame of each view (the context tubelet is [frame t - past_offset, frame t]), either explicit,
  ``<image key>_past`` (e.g. ``observation/image_past``), or kept by the server per connection
  (:class:`FrameHistory`), the client then sending every observation in order and, optionally, ``step``: its
  control-step counter (0 at an episode's start);
* ``noise`` (optional): the flow-matching start noise (K, A) float32, so that a remote evaluation draws the same
  per-episode noise as an in-process one;
* ``episode_id`` (optional, str): the episode it belongs to; a request without ``noise`` gets its episode's
  next draw of the server's per-episode noise (without ``episode_id``: the connection's current episode);
* ``reset`` (optional, bool): this observation starts a new episode (the connection's frame history is cleared);
  a message of control keys only, ``{"reset": True}``, ``{"episode_start": True}`` or ``{"episode_end": True}``,
  clears it without a decision and is answered ``{"episode": "started" | "ended"}``;
* ``replan_steps`` (optional, int >= 1): control steps between this client's observations (its replanning
  stride), kept for the connection: the past-frame offset of a client that sends no ``step``;
* ``rtc_prefix`` (optional, the ``rtc`` execution mode of ``vjepa_wam.control``): the plan that runs while the
  request is in flight, ``{"actions": (P, A) float, "frozen_steps": d, "max_guidance": beta}``; the chunk is then
  sampled with real-time chunking.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from vjepa_wam.control.config import PREFIX_KEY
from vjepa_wam.policy.request import (
    EPISODE_END,
    EPISODE_KEY,
    EPISODE_START,
    NOISE_KEY,
    OPTIONAL_KEYS,
    PAST_SUFFIX,
    PROMPT_KEY,
    RESET_KEY,
    STATE_KEY,
    STEP_KEY,
    STRIDE_KEY,
    PolicyRequest,
    WireKeys,
    default_image_keys,
    optional_count,
)

__all__ = ["CONTROL_KEYS", "EPISODE_END", "EPISODE_KEY", "EPISODE_START", "MAX_IMAGE_SIDE", "NOISE_KEY",
           "OPTIONAL_KEYS", "PAST_SUFFIX", "PREFIX_KEY", "RESET_KEY", "RESIZE_MODES", "STEP_KEY", "STRIDE_KEY",
           "FrameHistory", "ObservationSpec", "control_message", "default_image_keys", "optional_count", "packb",
           "pad_to_square", "unpackb"]
CONTROL_KEYS = (RESET_KEY, EPISODE_START, EPISODE_END, STRIDE_KEY)  # what a control message may hold
MAX_IMAGE_SIDE = 4096  # default bound of a received image's side (pixels)
RESIZE_MODES = ("stretch", "pad")


# -- framing ---------------------------------------------------------------------------------------------------
def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
        raise ValueError(f"cannot send a numpy {obj.dtype} value (object, void and complex dtypes are refused)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


packb = functools.partial(msgpack.packb, default=_encode)
unpackb = functools.partial(msgpack.unpackb, object_hook=_decode)


# -- what a served policy expects --------------------------------------------------------------------------------
def control_message(message: Any) -> str | None:
    """``"started"`` / ``"ended"`` when ``message`` is a control message (control keys only), else None."""
    if not isinstance(message, dict) or not message or any(k not in CONTROL_KEYS for k in message):
        return None
    flags = [k for k in (RESET_KEY, EPISODE_START, EPISODE_END) if k in message]
    if not flags:
        return None
    for k in flags:
        if not isinstance(message[k], (bool, np.bool_)):
            raise ValueError(f"{k!r} must be a bool, got {type(message[k]).__name__}")
    return "ended" if flags == [EPISODE_END] else "started"


@dataclass
class ObservationSpec:
    """The observation keys a served policy reads and the checks every observation passes.

    Args:
        views: camera names in model order.
        state_dim: state dims.
        chunk: action chunk length K (the shape of ``noise``).
        action_dim: action dims A.
        image_keys: view -> observation key (default :func:`default_image_keys`).
        state_key: the state's key.
        prompt_key: the instruction's key.
        max_image_side: the largest image side accepted (pixels).
    """

    views: list[str]
    state_dim: int
    chunk: int
    action_dim: int
    image_keys: dict[str, str] = field(default_factory=dict)
    state_key: str = STATE_KEY
    prompt_key: str = PROMPT_KEY
    max_image_side: int = MAX_IMAGE_SIDE

    def __post_init__(self) -> None:
        self.keys = WireKeys(self.views, self.image_keys, self.state_key, self.prompt_key)
        self.image_keys = dict(self.keys.image_keys)

    @property
    def required_keys(self) -> list[str]:
        return self.keys.required

    @property
    def past_keys(self) -> dict[str, str]:
        return self.keys.past_keys

    def parse(self, message: Any) -> PolicyRequest:
        """The checked request of a received observation (its ``frames``: view -> (2, H, W, 3) where the past frame
        was sent, else the current (H, W, 3)).

        Raises ValueError naming the offending key for a missing key, a wrong type, shape or dtype.
        """
        request = PolicyRequest.from_dict(message, self.keys)
        for view in self.views:
            key = self.keys.image_keys[view]
            h, w = request.current(view).shape[:2]
            if min(h, w) < 1 or max(h, w) > self.max_image_side:
                raise ValueError(f"{key!r} is {h} x {w}: each side must be 1 to {self.max_image_side} pixels")
        if request.state.shape != (self.state_dim,):
            raise ValueError(f"{self.state_key!r} must hold {self.state_dim} numbers, got shape {request.state.shape}")
        shape = (self.chunk, self.action_dim)
        if request.noise is not None and request.noise.shape != shape:
            raise ValueError(f"{NOISE_KEY!r} must be a float array of shape {shape}, got float {request.noise.shape}")
        prefix = request.prefix
        if prefix is not None and (len(prefix.actions_PA) > self.chunk
                                   or prefix.actions_PA.shape[1] != self.action_dim):
            raise ValueError(f"{PREFIX_KEY!r} must be {{'actions': (P <= {self.chunk}, {self.action_dim}) floats, "
                             f"'frozen_steps': int, 'max_guidance'}}, got actions {prefix.actions_PA.shape}")
        return request


def pad_to_square(frame_HWC: np.ndarray) -> np.ndarray:
    """A frame zero-padded to a centred square (the aspect ratio kept when it is then resized); itself if square."""
    h, w = frame_HWC.shape[:2]
    if h == w:
        return frame_HWC
    side = max(h, w)
    out = np.zeros((side, side, frame_HWC.shape[2]), frame_HWC.dtype)
    top, left = (side - h) // 2, (side - w) // 2
    out[top : top + h, left : left + w] = frame_HWC
    return out


class FrameHistory:
    """One connection's earlier frames, so the server supplies the past frame a client did not send.

    Each observation is stored at its control step: the client's ``step`` when sent, else one ``call_stride`` after
    the previous observation (0 first).  The past frame of step t is the newest stored frame at least
    ``past_offset`` steps old, or the episode's first frame while none is (as the simulators do).  A ``step`` that
    does not increase starts a new episode, as does a new prompt from a client that sends no ``step``, and so does
    :meth:`reset` (an explicit episode start).

    Args:
        past_offset: control steps between the past and the current frame.
        call_stride: control steps between two observations of a client that sends no ``step``.
    """

    def __init__(self, past_offset: int, call_stride: int) -> None:
        self.past_offset, self.call_stride = past_offset, call_stride
        self._frames: list[tuple[int, dict[str, np.ndarray]]] = []  # (step, view -> frame), oldest first
        self._prompt: str | None = None
        self.episodes = 0  # episodes this connection has started (keys the server's noise of its requests)

    def reset(self) -> None:
        """Forget every stored frame: the next observation starts an episode."""
        self._frames, self._prompt = [], None

    def past(self, current: dict[str, np.ndarray], step: int | None, prompt: str) -> dict[str, np.ndarray]:
        """Store ``current`` and return the past frame of every view."""
        last = self._frames[-1][0] if self._frames else None
        if step is None:
            step = 0 if last is None or prompt != self._prompt else last + self.call_stride
        if last is not None and (step <= last or (prompt != self._prompt and step == 0)):
            self._frames = []  # a new episode
        self.episodes += not self._frames
        self._prompt = prompt
        self._frames.append((step, {v: np.array(f, copy=True) for v, f in current.items()}))
        old = [i for i, (s, _) in enumerate(self._frames) if s <= step - self.past_offset]
        chosen = old[-1] if old else 0
        self._frames = self._frames[chosen:]  # never needed again: later steps look further ahead
        return self._frames[0][1]
