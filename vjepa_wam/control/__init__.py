"""Real-time control: how a policy's action chunks are executed, in simulation and on a robot.

* :mod:`vjepa_wam.control.config`: :class:`ControlConfig` (mode ``sync`` | ``sync_te`` | ``async`` | ``async_te``
  | ``rtc``, delay, ensembling, One-Euro filter, RTC guidance clip) and :class:`ActionPrefix`;
* :mod:`vjepa_wam.control.executor`: :class:`ChunkExecutor`, one episode step by step (shared by
  ``vjepa_wam.sim.base.run_episode`` and the robot-side loop);
* :mod:`vjepa_wam.control.filters`: :class:`TemporalEnsemble` and :class:`OneEuroFilter`;
* :mod:`vjepa_wam.control.rtc`: real-time chunking, guided flow sampling (torch; imported on use).

The robot-side loop over a policy server (:class:`vjepa_wam.serve.robot.RobotLoop`) runs the same executor.

Importing this package imports neither torch nor a simulator (simulator workers import it).
"""

from vjepa_wam.control.config import MODES, ActionPrefix, ControlConfig, OneEuroConfig
from vjepa_wam.control.executor import ChunkExecutor, action_jerk
from vjepa_wam.control.filters import OneEuroFilter, TemporalEnsemble

__all__ = ["MODES", "ActionPrefix", "ChunkExecutor", "ControlConfig", "OneEuroConfig", "OneEuroFilter",
           "TemporalEnsemble", "action_jerk"]
