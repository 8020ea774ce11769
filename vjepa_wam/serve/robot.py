"""The robot-side control loop over a policy server: one action per control tick, chunks requested on schedule.

:class:`RobotLoop` drives a robot at ``control_hz`` under a :class:`~vjepa_wam.control.config.ControlConfig`, with
the same :class:`~vjepa_wam.control.executor.ChunkExecutor` as the simulated rollouts.  A request runs in a
background thread, so in the asynchronous modes the robot keeps executing the running plan while the server
thinks; ``sync*`` waits for every chunk (the robot stands still meanwhile).  A chunk takes over at the first
tick at least ``delay`` steps after its request at which it has arrived; if the running plan runs out first,
the loop waits for it (a stall, counted).

The policy is anything with openpi's client interface, ``infer(observation: dict) -> {"actions": (K, A)}``:
:class:`vjepa_wam.serve.client.PolicyClient` (numpy, msgpack and websockets only: :meth:`RobotLoop.connect`)
or openpi-client's ``WebsocketClientPolicy`` for a ``vjepa-wam serve`` server, or an in-process adapter.  Each
:meth:`RobotLoop.run` is one episode: it starts with the policy's ``reset()`` (an explicit episode start on the
server).  The robot's ``observe()`` returns a :class:`vjepa_wam.policy.request.PolicyRequest` (the current frame
of every view, the state, the instruction); the loop sets its ``step``, the control step it was taken at (so the
server picks the past frame ``past_offset`` steps back whatever the replanning rate), and in ``rtc`` mode its
``prefix``, the running plan, for the server to sample the next chunk with real-time chunking; it is sent in its
wire form (``PolicyRequest.to_dict``) in the keys the server announces in its metadata (openpi's otherwise).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vjepa_wam.control.config import ControlConfig
from vjepa_wam.control.executor import ChunkExecutor, action_jerk
from vjepa_wam.policy.request import PolicyRequest, WireKeys


class ChunkPolicy(Protocol):
    """openpi's client policy interface."""

    def infer(self, obs: dict) -> dict: ...


@dataclass
class LoopStats:
    """What a :meth:`RobotLoop.run` did.

    Args:
        steps: actions sent.
        requests: chunks requested.
        delays: control steps from each request to its chunk taking over (the first chunk: 0, it is waited for).
        stalls: ticks at which the loop waited for a chunk because the running plan had run out.
        overruns: ticks that started late (a tick's work took longer than the control period).
        jerk: mean |second difference| of the sent actions.
    """

    steps: int = 0
    requests: int = 0
    delays: list[int] = field(default_factory=list)
    stalls: int = 0
    overruns: int = 0
    jerk: float | None = None


class RobotLoop:
    """Runs a robot from a chunk policy under a control mode.

    Args:
        policy: ``infer(observation) -> {"actions": (K, A)}`` (openpi client interface).
        control: the execution mode; ``latency_ms`` is turned into steps at ``control_hz``.
        exec_steps: actions executed per chunk before the next request.
        control_hz: the control rate.
        observe: returns the robot's current observation: a :class:`PolicyRequest` of the current frame per view
            ((H, W, 3) uint8), the raw state and the instruction.
        send: sends one (A,) raw action to the robot.
        clock: monotonic seconds (injectable for tests).
        sleep: sleeps for the given seconds.
    """

    def __init__(self, policy: ChunkPolicy, control: ControlConfig, exec_steps: int, control_hz: float,
                 observe: Callable[[], PolicyRequest], send: Callable[[np.ndarray], None],
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        if control_hz <= 0:
            raise ValueError(f"RobotLoop.control_hz must be > 0, got {control_hz}")
        self.policy, self.control, self.exec_steps, self.control_hz = policy, control, exec_steps, control_hz
        self.observe, self.send, self.clock, self.sleep = observe, send, clock, sleep
        self._keys: WireKeys | None = None  # the server's key table, read at the first request
        self._keys_read = False

    @classmethod
    def connect(cls, url: str, control: ControlConfig, exec_steps: int, control_hz: float,
                observe: Callable[[], PolicyRequest], send: Callable[[np.ndarray], None],
                api_key: str | None = None, **kwargs: Any) -> RobotLoop:
        """A loop over ``vjepa-wam serve`` at ``url`` through the light client (it declares ``exec_steps`` as its
        replanning stride)."""
        from vjepa_wam.serve.client import PolicyClient

        return cls(PolicyClient(url, api_key, replan_steps=exec_steps), control, exec_steps, control_hz, observe,
                   send, **kwargs)

    def keys(self) -> WireKeys | None:
        """The key table of the policy's metadata (``get_server_metadata()``); None (openpi's keys) without one."""
        if not self._keys_read:
            metadata = getattr(self.policy, "get_server_metadata", dict)()
            if isinstance(metadata, Mapping) and "views" in metadata:
                self._keys = WireKeys.from_metadata(metadata)
            self._keys_read = True
        return self._keys

    def _request(self, executor: ChunkExecutor, step: int) -> dict:
        observed = self.observe()
        if not isinstance(observed, PolicyRequest):
            raise TypeError(f"RobotLoop.observe must return a PolicyRequest (current frame per view, state, "
                            f"instruction), got {type(observed).__name__}")
        request = observed.replace(step=step, prefix=executor.prefix(step))
        executor.sent(step)
        return request.to_dict(self.keys())

    def _infer(self, obs: dict) -> np.ndarray:
        return np.asarray(self.policy.infer(obs)["actions"], dtype=np.float64)

    def run(self, steps: int) -> LoopStats:
        """One episode: sends ``steps`` actions, one per tick; returns what happened."""
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset()  # the episode's start: the server forgets the previous episode's frames
        executor = ChunkExecutor(self.control, self.exec_steps, self.control_hz)
        stats, sent = LoopStats(), []
        period, pending = 1.0 / self.control_hz, None
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-request") as pool:
            next_tick = self.clock()
            for step in range(steps):
                for _ in range(2):  # a chunk taking over may let the next request go out at the same step
                    if pending is not None and self._takes_over(executor, pending, step, stats):
                        requested_at = executor.in_flight_since
                        assert requested_at is not None
                        executor.receive(pending.result(), step)
                        stats.delays.append(step - requested_at)
                        pending = None
                    if executor.due(step):
                        pending = pool.submit(self._infer, self._request(executor, step))
                        stats.requests += 1
                action_A = executor.action(step)
                self.send(action_A)
                sent.append(action_A)
                next_tick += period
                slack = next_tick - self.clock()
                if slack > 0:
                    self.sleep(slack)
                else:
                    stats.overruns += 1
                    next_tick = self.clock()
        stats.steps, stats.jerk = len(sent), action_jerk(np.stack(sent)) if sent else None
        return stats

    def _takes_over(self, executor: ChunkExecutor, pending: Future, step: int, stats: LoopStats) -> bool:
        """Whether the in-flight chunk is installed at ``step`` (waiting for it when it must be)."""
        if step < executor.takeover_step():
            return False
        if not self.control.asynchronous or pending.done():
            return True  # sync modes wait for it
        if not executor.covers(step):
            stats.stalls += executor.has_plan  # the first chunk is waited for by design
            return True  # .result() blocks until it arrives
        return False
