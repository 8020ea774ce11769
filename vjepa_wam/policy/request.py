"""The one request a policy answers: :class:`PolicyRequest`, and its wire form (``to_dict`` / ``from_dict``).

Every caller builds this type: a simulator episode (``vjepa_wam.sim.base.run_episode``), the rollout worker's pipe
(``vjepa_wam.sim.worker``), the in-process evaluation, the websocket server and clients (``vjepa_wam.serve``) and
the robot-side loop (``vjepa_wam.serve.robot``).  Its wire form is openpi's observation dict (msgpack-numpy
compatible with openpi-client 0.1.2) and :class:`WireKeys` is the one table from a field to its key: the
instruction travels as ``prompt`` (what openpi clients send), the first view as ``observation/image``, the second as
``observation/wrist_image``, a view's past frame as ``<image key>_past``; the control keys are :data:`STEP_KEY`,
:data:`NOISE_KEY`, :data:`RESET_KEY` (the ``first`` field; ``episode_start`` is read as its alias),
:data:`STRIDE_KEY`, :data:`EPISODE_KEY` and ``rtc_prefix`` (:data:`vjepa_wam.control.config.PREFIX_KEY`).

:meth:`PolicyRequest.from_dict` checks what any policy needs (types, dtypes, image layout, finiteness) and raises
one ``ValueError`` naming the key; the checks that depend on the served model (state dims, noise shape, image side)
are the server's (``vjepa_wam.serve.protocol.ObservationSpec``).  Plain Python + numpy: simulator workers and the
light robot client import this module without torch.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from vjepa_wam.control.config import PREFIX_KEY, ActionPrefix

PAST_SUFFIX = "_past"
STATE_KEY, PROMPT_KEY = "observation/state", "prompt"
STEP_KEY, NOISE_KEY, RESET_KEY, STRIDE_KEY, EPISODE_KEY = "step", "noise", "reset", "replan_steps", "episode_id"
EPISODE_START, EPISODE_END = "episode_start", "episode_end"
OPTIONAL_KEYS = (STEP_KEY, NOISE_KEY, RESET_KEY, EPISODE_START, STRIDE_KEY, EPISODE_KEY, PREFIX_KEY)


def default_image_keys(views: Sequence[str]) -> dict[str, str]:
    """openpi's keys: the first view ``observation/image``, the second ``observation/wrist_image``."""
    named = ["observation/image", "observation/wrist_image"]
    return {v: named[i] if i < len(named) else f"observation/{v}" for i, v in enumerate(views)}


@dataclass(frozen=True)
class WireKeys:
    """The protocol's key table: which key of the wire dict carries which field of a :class:`PolicyRequest`.

    Args:
        views: camera names in model order.
        image_keys: view -> key of its current frame (default :func:`default_image_keys`; given ones override).
        state: the state's key.
        instruction: the instruction's key (openpi's ``prompt``).
    """

    views: tuple[str, ...]
    image_keys: Mapping[str, str] = field(default_factory=dict)
    state: str = STATE_KEY
    instruction: str = PROMPT_KEY

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", tuple(self.views))
        unknown = sorted(set(self.image_keys) - set(self.views))
        if unknown:
            raise ValueError(f"image keys given for views {unknown}; the policy's views are {list(self.views)}")
        object.__setattr__(self, "image_keys", {**default_image_keys(self.views), **self.image_keys})

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, Any]) -> WireKeys:
        """The key table a server announces on connect (``views``, ``image_keys``, ``state_key``, ``prompt_key``)."""
        return cls(metadata["views"], metadata.get("image_keys") or {}, metadata.get("state_key", STATE_KEY),
                   metadata.get("prompt_key", PROMPT_KEY))

    @property
    def past_keys(self) -> dict[str, str]:
        return {v: self.image_keys[v] + PAST_SUFFIX for v in self.views}

    @property
    def required(self) -> list[str]:
        return [self.image_keys[v] for v in self.views] + [self.state, self.instruction]


@dataclass(frozen=True)
class WireField:
    """How one optional field of a :class:`PolicyRequest` travels: its key, the wire value of a set field, and the
    checked field value of a received message (its default when the key is absent)."""

    key: str
    encode: Callable[[Any], Any]
    decode: Callable[[Mapping[str, Any], str], Any]


def _text(message: Mapping[str, Any], key: str) -> str:
    value = message.get(key, "")
    if not isinstance(value, str):
        raise ValueError(f"{key!r} must be a str, got {type(value).__name__}")
    return value


def _first(message: Mapping[str, Any], key: str) -> bool:
    first = message.get(key, False) or message.get(EPISODE_START, False)
    if not isinstance(first, (bool, np.bool_)):
        raise ValueError(f"{key!r} / {EPISODE_START!r} must be a bool, got {type(first).__name__}")
    return bool(first)


@dataclass
class PolicyRequest:
    """One request for an action chunk.

    Args:
        frames: view -> (2, H, W, 3) uint8 [past, current] (the past frame ``past_offset`` control steps earlier,
            the episode's first frame while there is none), or (H, W, 3): the current frame only (a served policy
            then takes the past frame from the connection's history).
        state: (S,) float32 raw proprioception at the current frame.
        instruction: the task instruction.
        episode_id: which episode it belongs to (keys the policy's flow noise, :class:`vjepa_wam.policy.EpisodeNoise`).
        prefix: real-time chunking (``control.mode: rtc``): the plan that runs while this request is in flight.
        first: the first request of an (attempt at an) episode: the policy restarts the episode's noise generator,
            a server forgets the connection's earlier frames.
        noise: (K, A) float32 flow-matching start noise given by the caller (else the policy draws the episode's).
        step: the control step of the current frame (0 at the episode's start), for a server's frame history.
        stride: control steps between this caller's requests (its replanning stride), for a server's frame history.
    """

    frames: dict[str, np.ndarray]
    state: np.ndarray
    instruction: str
    episode_id: str = ""
    prefix: ActionPrefix | None = None
    first: bool = False
    noise: np.ndarray | None = None
    step: int | None = None
    stride: int | None = None

    # The wire form of every field but frames, state and instruction (which the key table places): a served field
    # is one field above and one row here.
    OPTIONAL_FIELDS: ClassVar[dict[str, WireField]] = {
        "episode_id": WireField(EPISODE_KEY, str, _text),
        "prefix": WireField(PREFIX_KEY, lambda prefix: prefix.to_dict(), lambda m, k: _prefix(m, k)),
        "first": WireField(RESET_KEY, bool, _first),
        "noise": WireField(NOISE_KEY, lambda noise: np.asarray(noise, dtype=np.float32), lambda m, k: _noise(m, k)),
        "step": WireField(STEP_KEY, int, lambda m, k: optional_count(m, k, 0)),
        "stride": WireField(STRIDE_KEY, int, lambda m, k: optional_count(m, k, 1)),
    }

    # -- views ---------------------------------------------------------------------------------------------------
    def view_names(self, views: Sequence[str]) -> list[str]:
        """This request's camera names in the order of ``views``: by name when it has them all, else by position."""
        cams = list(self.frames)
        names = list(views) if all(v in self.frames for v in views) else cams
        if len(names) != len(views):
            raise ValueError(f"request of episode {self.episode_id or '?'} has cameras {cams}, the policy expects "
                             f"views {list(views)}")
        return names

    def current(self, view: str) -> np.ndarray:
        frames = np.asarray(self.frames[view])
        return frames[-1] if frames.ndim == 4 else frames

    def past(self, view: str) -> np.ndarray | None:
        frames = np.asarray(self.frames[view])
        return frames[0] if frames.ndim == 4 else None

    def replace(self, **changes: Any) -> PolicyRequest:
        return dataclasses.replace(self, **changes)

    # -- the wire form ---------------------------------------------------------------------------------------------
    def to_dict(self, keys: WireKeys | None = None) -> dict[str, Any]:
        """openpi's observation dict (``keys``: the server's table; default openpi's keys in this request's camera
        order); the optional fields travel only when set."""
        keys = keys or WireKeys(tuple(self.frames))
        out: dict[str, Any] = {keys.state: np.asarray(self.state, dtype=np.float32),
                               keys.instruction: self.instruction}
        for view, name in zip(keys.views, self.view_names(keys.views)):
            out[keys.image_keys[view]] = self.current(name)
            past = self.past(name)
            if past is not None:
                out[keys.past_keys[view]] = past
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for name, wire in self.OPTIONAL_FIELDS.items():
            value = getattr(self, name)
            if value is not None and (isinstance(value, np.ndarray) or value != defaults[name]):
                out[wire.key] = wire.encode(value)
        return out

    @classmethod
    def from_dict(cls, message: Any, keys: WireKeys) -> PolicyRequest:
        """The request of a received wire dict; one ``ValueError`` naming the key for anything malformed (a missing
        key, a wrong type, dtype or layout, a non-finite number). Keys it does not know are ignored (openpi
        clients may send more)."""
        if not isinstance(message, Mapping):
            raise ValueError(f"an observation must be a dict, got {type(message).__name__}")
        missing = [k for k in keys.required if k not in message]
        if missing:
            raise ValueError(f"observation lacks {missing}; this policy expects keys {keys.required} "
                             f"(optional: {sorted(keys.past_keys.values())}, {list(OPTIONAL_KEYS)})")
        frames = {}
        for view in keys.views:
            key, past_key = keys.image_keys[view], keys.past_keys[view]
            current = _image(message, key)
            if past_key in message:
                past = _image(message, past_key)
                if past.shape != current.shape:
                    raise ValueError(f"{past_key!r} is {past.shape}, its current frame {key!r} is {current.shape}")
                frames[view] = np.stack([past, current])
            else:
                frames[view] = current
        instruction = message[keys.instruction]
        if not isinstance(instruction, str) or not instruction.strip():
            got = repr(instruction) if isinstance(instruction, str) else type(instruction).__name__
            raise ValueError(f"{keys.instruction!r} must be a str (not empty), got {got}")
        optional = {name: wire.decode(message, wire.key) for name, wire in cls.OPTIONAL_FIELDS.items()}
        return cls(frames, _vector(message, keys.state), instruction, **optional)


# -- the checks of single fields ---------------------------------------------------------------------------------
def _image(message: Mapping[str, Any], key: str) -> np.ndarray:
    image = message[key]
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"{key!r} must be a (H, W, 3) uint8 image, got {got}")
    return image


def _vector(message: Mapping[str, Any], key: str) -> np.ndarray:
    state = message[key]
    state = np.asarray(state) if isinstance(state, (list, tuple, np.ndarray)) else None
    if state is None or state.dtype.kind not in "fiu" or state.ndim != 1:
        got = "not numeric" if state is None or state.dtype.kind not in "fiu" else f"shape {state.shape}"
        raise ValueError(f"{key!r} must be a vector of numbers, got {got}")
    state = state.astype(np.float32)
    if not np.isfinite(state).all():
        raise ValueError(f"{key!r} holds non-finite values")
    return state


def _noise(message: Mapping[str, Any], key: str) -> np.ndarray | None:
    noise = message.get(key)
    if noise is None:
        return None
    if not isinstance(noise, np.ndarray) or noise.dtype.kind != "f" or noise.ndim != 2:
        got = f"{noise.dtype} {noise.shape}" if isinstance(noise, np.ndarray) else type(noise).__name__
        raise ValueError(f"{key!r} must be a (K, A) float array, got {got}")
    noise = noise.astype(np.float32)
    if not np.isfinite(noise).all():
        raise ValueError(f"{key!r} holds non-finite values (NaN or inf)")
    return noise


def _prefix(message: Mapping[str, Any], key: str) -> ActionPrefix | None:
    prefix = message.get(key)
    if prefix is None:
        return None
    try:
        parsed = ActionPrefix.from_dict(prefix)
        ok = np.asarray(prefix["actions"]).dtype.kind == "f" and bool(np.isfinite(parsed.actions_PA).all())
    except (TypeError, KeyError, ValueError, AttributeError, IndexError):
        ok = False
    if not ok:
        raise ValueError(f"{key!r} must be {{'actions': (P, A) finite floats, 'frozen_steps': int in 0..P, "
                         f"'max_guidance': float}}")
    return parsed


def optional_count(message: Mapping[str, Any], key: str, low: int) -> int | None:
    """An optional integer field >= ``low`` (``step``: a control-step count; ``replan_steps``: a stride)."""
    value = message.get(key)
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        what = "a control-step count" if key == STEP_KEY else "a number of control steps"
        raise ValueError(f"{key!r} must be {what} >= {low}, got {value!r}")
    return int(value)
