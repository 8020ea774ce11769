"""How action chunks are executed: the one configuration of rollouts and of a robot-side loop.

``ControlConfig(mode=..., delay_steps=... | latency_ms=..., ensemble_decay=..., one_euro=OneEuroConfig(...),
max_guidance=...)``.  Modes:

* ``sync``: the world waits while the policy thinks (today's simulation protocol); the delay does not enter;
* ``sync_te``: ``sync`` with temporal ensembling of the overlapping chunks (ACT; the paper's real-robot loop);
* ``async``: the next chunk is requested while the current one runs and arrives ``delay`` control steps later;
  meanwhile the previous plan keeps running, and the new chunk starts at its step ``delay``;
* ``async_te``: ``async`` with temporal ensembling;
* ``rtc``: ``async`` with real-time chunking (Black, Galliker and Levine, 2025): the new chunk is sampled with
  its first ``delay`` actions held to the ones executed meanwhile and a decaying pull towards the rest of the
  previous plan (``vjepa_wam.control.rtc``).

The delay is ``delay_steps``, or ``ceil(latency_ms * control_hz / 1000)`` (178 ms at 20 Hz: 4 steps).  The
number of actions executed per chunk is the suite's (or the robot's) ``exec_steps``; with a delay above it, one
request is in flight at a time, so a chunk runs ``max(exec_steps, delay)`` steps.  Plain Python (no torch): the
configuration crosses into simulator workers as a JSON dict.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, get_args

import numpy as np

from vjepa_wam.core.checkpoint_file import allow
from vjepa_wam.core.settings import Nested, OneOf, Range, Setting, check_settings

Mode = Literal["sync", "sync_te", "async", "async_te", "rtc"]
MODES: tuple[str, ...] = get_args(Mode)
PREFIX_KEY = "rtc_prefix"  # the observation key of an ActionPrefix sent to a policy server (rtc mode)


@dataclass(frozen=True)
class OneEuroConfig:
    """One-Euro filter (Casiez, Roussel and Vogel, 2012) on the executed actions, per action dim.

    Args:
        min_cutoff: cutoff frequency (Hz) at rest: lower smooths more, lags more.
        beta: how fast the cutoff rises with the signal's speed (0: a fixed low-pass at ``min_cutoff``).
        d_cutoff: cutoff frequency (Hz) of the low-pass on the speed estimate.
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "min_cutoff": Range(lo=0, lo_open=True, why="Hz"), "beta": Range(lo=0),
        "d_cutoff": Range(lo=0, lo_open=True, why="Hz"),
    }

    min_cutoff: float = 1.0
    beta: float = 0.0
    d_cutoff: float = 1.0

    def __post_init__(self) -> None:
        check_settings("control.one_euro", OneEuroConfig, vars(self))


@dataclass(frozen=True)
class ControlConfig:
    """Execution of the policy's action chunks (module docstring for the modes).

    Args:
        mode: ``sync``, ``sync_te``, ``async``, ``async_te`` or ``rtc``.
        delay_steps: inference delay in control steps (asynchronous modes); give this or ``latency_ms``.
        latency_ms: inference latency in milliseconds, turned into steps at ``control_hz``.
        control_hz: control rate for ``latency_ms`` and the One-Euro filter (None: the suite's ``fps``).
        ensemble_decay: temporal-ensembling weight decay per newer chunk (``*_te`` modes; 0: a plain mean;
            negative: newer chunks weigh more).
        one_euro: One-Euro filter on the executed actions (None: unfiltered).
        max_guidance: RTC's guidance-weight clip beta (the paper uses 5).
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "mode": OneOf(MODES),
        "delay_steps": Range(lo=0, integer=True, optional=True, why="control steps; null: latency_ms or 0"),
        "latency_ms": Range(lo=0, optional=True, why="milliseconds; null: delay_steps"),
        "control_hz": Range(lo=0, lo_open=True, optional=True, why="Hz; null: the suite's fps"),
        "ensemble_decay": Range(why="0: a plain mean; negative: newer chunks weigh more"),
        "one_euro": Nested(OneEuroConfig),
        "max_guidance": Range(lo=0, why="RTC's guidance-weight clip, 5 in the paper"),
    }

    mode: Mode = "sync"
    delay_steps: int | None = None
    latency_ms: float | None = None
    control_hz: float | None = None
    ensemble_decay: float = 0.1
    one_euro: OneEuroConfig | None = None
    max_guidance: float = 5.0

    def __post_init__(self) -> None:
        check_settings("control", ControlConfig, vars(self))
        if self.delay_steps is not None and self.latency_ms is not None:
            raise ValueError("control: give delay_steps or latency_ms, not both")
        if isinstance(self.one_euro, Mapping):  # from YAML / JSON
            object.__setattr__(self, "one_euro", OneEuroConfig(**self.one_euro))

    @property
    def asynchronous(self) -> bool:
        return self.mode in ("async", "async_te", "rtc")

    @property
    def ensembled(self) -> bool:
        return self.mode.endswith("_te")

    def rate(self, default_hz: float) -> float:
        return float(self.control_hz or default_hz)

    def delay(self, default_hz: float) -> int:
        """Control steps a request is in flight: 0 when the world waits (``sync*``)."""
        if not self.asynchronous:
            return 0
        if self.latency_ms is not None:
            return math.ceil(self.latency_ms * self.rate(default_hz) / 1000.0 - 1e-9)
        return int(self.delay_steps or 0)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> ControlConfig:
        """From a JSON/YAML mapping; an unknown key is an error naming the known ones."""
        data = dict(data or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown control settings {unknown}; known: {sorted(known)}")
        if isinstance(data.get("one_euro"), Mapping):
            fields = {f.name for f in dataclasses.fields(OneEuroConfig)}
            bad = sorted(set(data["one_euro"]) - fields)
            if bad:
                raise ValueError(f"unknown control.one_euro settings {bad}; known: {sorted(fields)}")
        return cls(**data)


@dataclass
class ActionPrefix:
    """What a real-time-chunking request carries: the plan that runs while it is in flight.

    Args:
        actions_PA: the running plan's raw actions for the new chunk's steps 0 .. P-1 (P = K - execution horizon).
        frozen_steps: d, the first ``d`` of them are executed before the new chunk arrives (held exactly).
        max_guidance: the guidance-weight clip beta.
    """

    actions_PA: np.ndarray
    frozen_steps: int
    max_guidance: float

    def __post_init__(self) -> None:
        self.actions_PA = np.asarray(self.actions_PA, dtype=np.float32)
        if self.actions_PA.ndim != 2 or not 0 <= self.frozen_steps <= len(self.actions_PA):
            raise ValueError(f"ActionPrefix: actions of shape {self.actions_PA.shape} with frozen_steps "
                             f"{self.frozen_steps}; expected (P, A) with 0 <= frozen_steps <= P")

    def to_dict(self) -> dict[str, Any]:
        return {"actions": self.actions_PA, "frozen_steps": self.frozen_steps, "max_guidance": self.max_guidance}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ActionPrefix:
        return cls(np.asarray(data["actions"]), int(data["frozen_steps"]), float(data["max_guidance"]))


allow(ControlConfig, OneEuroConfig)  # a stage module's hyper-parameters may hold them in checkpoints
