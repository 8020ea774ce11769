"""The control step by step: when to request a chunk, when it takes over, which action runs.

:class:`ChunkExecutor` is one episode's state, shared by the simulated rollouts (``vjepa_wam.sim.base.run_episode``,
where a delay of d steps is simulated exactly) and the robot-side loop over a policy server
(``vjepa_wam.serve.robot.RobotLoop``, where the delay is real).  Step t is the control step whose observation
is the one after t executed actions.

* A request goes out at steps 0, s, 2s, ... with s = max(exec_steps, delay): one request is in flight at a time.
* The first chunk is waited for (a robot is at rest before its first plan).  Every later chunk, requested at
  step r, takes over at step r + delay (or when it arrives, if later) and runs from its row ``step - r``: its
  row i is the action for step r + i.  Until then the previous plan keeps running.
* The action of a step is the running plan's row for it (``*_te``: the temporal ensemble of every arrived chunk's
  row for it), then the One-Euro filter when configured.
* ``rtc``: a request carries the running plan from the request's step on (:meth:`prefix`); its first ``delay``
  rows are the actions that will run while it is in flight.

Plain numpy.  Shape letters: K chunk steps, A action dims, P prefix steps.
"""

from __future__ import annotations

import numpy as np

from vjepa_wam.control.config import ActionPrefix, ControlConfig
from vjepa_wam.control.filters import OneEuroFilter, TemporalEnsemble


class ChunkExecutor:
    """One episode's chunk execution under a :class:`ControlConfig`.

    Args:
        config: the execution mode, delay, ensembling and filter.
        exec_steps: actions executed per chunk before the next request (the suite's or the robot's).
        control_hz: the control rate (for ``latency_ms`` and the One-Euro filter, unless the config sets one).
    """

    def __init__(self, config: ControlConfig, exec_steps: int, control_hz: float) -> None:
        if exec_steps < 1:
            raise ValueError(f"exec_steps must be >= 1, got {exec_steps}")
        self.config = config
        self.delay = config.delay(control_hz)
        self.horizon = max(int(exec_steps), self.delay)
        self.ensemble = TemporalEnsemble(config.ensemble_decay) if config.ensembled else None
        euro = config.one_euro
        self.filter = None if euro is None else OneEuroFilter(config.rate(control_hz), euro.min_cutoff, euro.beta,
                                                              euro.d_cutoff)
        self._plan_KA: np.ndarray | None = None
        self._plan_start = 0  # the step of the running plan's row 0
        self.in_flight_since: int | None = None
        self.next_request = 0

    @property
    def min_chunk(self) -> int:
        """Actions a chunk must hold: it runs from row ``delay`` until the next chunk takes over at row s + delay."""
        return self.horizon + self.delay

    def request_steps(self, max_steps: int) -> list[int]:
        """The steps at which requests go out in an episode of ``max_steps`` steps (sent on schedule)."""
        return list(range(0, max_steps, self.horizon))

    def due(self, step: int) -> bool:
        return self.in_flight_since is None and step >= self.next_request

    def prefix(self, step: int) -> ActionPrefix | None:
        """What an ``rtc`` request sent at ``step`` carries (None in other modes and for the first chunk)."""
        if self.config.mode != "rtc" or self._plan_KA is None:
            return None
        rest_PA = self._plan_KA[step - self._plan_start:]
        if len(rest_PA) < self.delay:
            raise ValueError(f"the running plan has {len(rest_PA)} actions left for a delay of {self.delay} steps")
        return ActionPrefix(rest_PA, self.delay, self.config.max_guidance)

    def sent(self, step: int) -> None:
        """A request went out at ``step`` (with the observation of that step)."""
        assert self.in_flight_since is None, "one request in flight at a time"
        self.in_flight_since, self.next_request = step, step + self.horizon

    def takeover_step(self) -> int:
        """The earliest step at which the in-flight chunk replaces the running plan."""
        assert self.in_flight_since is not None, "no request in flight"
        return self.in_flight_since + (self.delay if self._plan_KA is not None else 0)

    @property
    def has_plan(self) -> bool:
        return self._plan_KA is not None

    def covers(self, step: int) -> bool:
        """Whether the running plan still has an action for ``step``."""
        return self._plan_KA is not None and step - self._plan_start < len(self._plan_KA)

    def receive(self, chunk_KA: np.ndarray, step: int) -> None:
        """The in-flight chunk takes over at ``step`` (>= :meth:`takeover_step`)."""
        assert self.in_flight_since is not None and step >= self.takeover_step(), "chunk installed too early"
        chunk_KA = np.asarray(chunk_KA, dtype=np.float64)
        if len(chunk_KA) < self.min_chunk:
            raise ValueError(f"a chunk of {len(chunk_KA)} actions cannot run {self.horizon} steps after a delay of "
                             f"{self.delay}: lower the delay or exec_steps to at most {len(chunk_KA)} in all")
        self._plan_KA, self._plan_start = chunk_KA, self.in_flight_since
        if self.ensemble is not None:
            self.ensemble.add(self.in_flight_since, chunk_KA)
        self.in_flight_since = None

    def action(self, step: int) -> np.ndarray:
        """(A,) the action executed at ``step`` (raw; a suite's gripper binarization comes after)."""
        if not self.covers(step):
            raise ValueError(f"no plan covers step {step} (the running chunk started at step {self._plan_start})")
        assert self._plan_KA is not None
        action_A = self._plan_KA[step - self._plan_start] if self.ensemble is None else self.ensemble.action(step)
        return action_A if self.filter is None else self.filter(action_A)


def action_jerk(actions_TA: np.ndarray) -> float | None:
    """Mean |second difference| of an executed action sequence (None when shorter than 3 steps)."""
    actions_TA = np.asarray(actions_TA, dtype=np.float64)
    if len(actions_TA) < 3:
        return None
    return float(np.abs(np.diff(actions_TA, n=2, axis=0)).mean())
