"""RoboCasa-GR1 tabletop tasks (GR-1 humanoid, arms + waist + Fourier hands): 24 tasks x 50 episodes.

Protocol (docs/reference.md "Evaluation protocols", GR00T's simulation service): the 24 gym ids of
robocasa/robocasa-gr1-tabletop-tasks (``gr1_unified/<Task>_GR1ArmsAndWaistFourierHands_Env``), at most
720 steps, the whole 16-step chunk executed before replanning, no settling, 50 episodes per task, the
suite score is the macro mean over tasks (``task_mean`` in ``evaluate.summarize``).  One egocentric view
(``video.ego_view_pad_res256_freq20``: the 1280x800 ``egoview`` render flipped upright, padded square,
resized to 256), the model encodes it at 224; past frame 4 steps earlier (offsets -4, 0, 4, ... at 20 Hz).

State and action are the 29-d absolute joint vectors in GR00T's ``fourier_gr1_arms_waist`` key order:
left_arm 7, right_arm 7, left_hand 6, right_hand 6, waist 3.  The gym env takes the action as a dict of
``action.<part>`` arrays and reports ``info["success"]``.

The environment needs robosuite 1.5 and RoboCasa from their repositories plus mujoco 3.2.6, so it runs in
its own interpreter (``python=`` of the evaluation); nothing here imports them at module level.
Episode i of a task resets with seed i.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vjepa_wam.sim.base import CameraGate, EnvSpec, EpisodeSpec, Observation, SimEnv, select_tasks

_PREFIX, _SUFFIX = "gr1_unified/", "_GR1ArmsAndWaistFourierHands_Env"
_ARTICULATED = ("PnPCupToDrawerClose", "PnPPotatoToMicrowaveClose", "PnPMilkToMicrowaveClose",
                "PnPBottleToCabinetClose", "PnPWineToCabinetClose", "PnPCanToDrawerClose")
_REARRANGEMENT = tuple(f"PosttrainPnPNovelFrom{pair}SplitA" for pair in (
    "CuttingboardToBasket", "CuttingboardToCardboardbox", "CuttingboardToPan", "CuttingboardToPot",
    "CuttingboardToTieredbasket", "PlacematToBasket", "PlacematToBowl", "PlacematToPlate", "PlacematToTieredshelf",
    "PlateToBowl", "PlateToCardboardbox", "PlateToPan", "PlateToPlate", "TrayToCardboardbox", "TrayToPlate",
    "TrayToPot", "TrayToTieredbasket", "TrayToTieredshelf"))
GR1_TASKS = tuple(f"{_PREFIX}{name}{_SUFFIX}" for name in _ARTICULATED + _REARRANGEMENT)
PARTS = (("left_arm", 7), ("right_arm", 7), ("left_hand", 6), ("right_hand", 6), ("waist", 3))


@dataclass(frozen=True)
class GR1Protocol:
    """The published RoboCasa-GR1 evaluation settings."""

    max_steps: int = 720
    chunk: int = 16
    exec_steps: int = 16
    episodes_per_task: int = 50
    past_offset: int = 4
    image_size: int = 256
    model_size: int = 224
    camera: str = "ego_view"
    image_key: str = "video.ego_view_pad_res256_freq20"
    render_observable: str = "egoview_image"
    state_dim: int = 29
    action_dim: int = 29
    control_hz: int = 20


GR1_PROTOCOL = GR1Protocol()


def short_name(task: str) -> str:
    """``gr1_unified/PnPCupToDrawerClose_GR1ArmsAndWaistFourierHands_Env`` -> ``PnPCupToDrawerClose``."""
    return task.removeprefix(_PREFIX).removesuffix(_SUFFIX)


def category(task: str) -> str:
    return "articulated" if short_name(task) in _ARTICULATED else "rearrangement"


def split_action(action_A: np.ndarray) -> dict[str, np.ndarray]:
    """29-d vector -> the gym env's ``action.<part>`` dict."""
    action_A = np.asarray(action_A, dtype=np.float64)
    if action_A.shape != (GR1_PROTOCOL.action_dim,):
        raise ValueError(f"RoboCasa-GR1 actions are {GR1_PROTOCOL.action_dim}-d; got shape {action_A.shape}")
    bounds = np.cumsum([0] + [n for _, n in PARTS])
    return {f"action.{name}": action_A[start:stop] for (name, _), start, stop in zip(PARTS, bounds[:-1], bounds[1:])}


def join_state(obs: Mapping[str, Any]) -> np.ndarray:
    """The gym env's ``state.<part>`` entries -> 29-d vector."""
    missing = [f"state.{name}" for name, _ in PARTS if f"state.{name}" not in obs]
    if missing:
        raise ValueError(f"RoboCasa-GR1 observation lacks {missing}")
    return np.concatenate([np.asarray(obs[f"state.{name}"], dtype=np.float32).reshape(-1) for name, _ in PARTS])


class RoboCasaGR1Env(SimEnv):
    """One RoboCasa-GR1 tabletop task through its gymnasium id.

    Args:
        task: gym id (one of ``GR1_TASKS``) or its short name.
        max_steps: step limit (default 720).
    """

    protocol = GR1_PROTOCOL

    def __init__(self, task: str = GR1_TASKS[0], max_steps: int | None = None) -> None:
        p = self.protocol
        self.task = GR1_TASKS[select_tasks([short_name(t) for t in GR1_TASKS], [short_name(task)], "RoboCasa-GR1")[0]]
        self.spec = EnvSpec(cameras=(p.camera,), image_size=p.image_size, model_size=p.model_size,
                            state_dim=p.state_dim, action_dim=p.action_dim, max_steps=max_steps or p.max_steps,
                            exec_steps=p.exec_steps, past_offset=p.past_offset, fps=p.control_hz)
        import gymnasium
        import robocasa_gr1.utils.gym_utils.gymnasium_groot  # noqa: F401  (registers the gr1_unified/* ids)

        self._env = gymnasium.make(self.task, enable_render=True)
        self._robosuite = self._env.unwrapped.env
        self._gate = CameraGate(self._robosuite, [p.render_observable])

    def _observation(self, obs: Mapping[str, Any]) -> Observation:
        instruction = str(self._robosuite.get_ep_meta().get("lang", ""))
        return Observation({self.protocol.camera: np.asarray(obs[self.protocol.image_key], dtype=np.uint8)},
                           join_state(obs), instruction)

    def reset(self, seed: int | None = None, init_state: int | None = None, render: bool = True) -> Observation | None:
        self._gate.open = render
        obs, _ = self._env.reset(seed=seed)
        self._gate.install()
        return self._observation(obs) if render else None

    def step(self, action: np.ndarray, render: bool = True) -> tuple[Observation | None, bool]:
        self._gate.open = render
        obs, _, _, _, info = self._env.step(split_action(action))
        return (self._observation(obs) if render else None), bool(info.get("success", False))

    def close(self) -> None:
        self._env.close()

    @classmethod
    def episodes(cls, tasks: Sequence[str] | None = None, episodes_per_task: int | None = None,
                 **options: Any) -> list[EpisodeSpec]:
        """Episode i of each selected task resets with seed i."""
        if options:
            raise ValueError(f"unknown RoboCasa-GR1 listing options {sorted(options)}")
        count = cls.protocol.episodes_per_task if episodes_per_task is None else episodes_per_task
        names = [short_name(t) for t in GR1_TASKS]
        selected = select_tasks(names, None if tasks is None else [short_name(str(t)) for t in tasks], "RoboCasa-GR1")
        return [EpisodeSpec(f"robocasa_gr1/{names[k]}/{i:03d}", "robocasa_gr1", names[k],
                            category=category(GR1_TASKS[k]), seed=i, env_kwargs={"task": GR1_TASKS[k]})
                for k in selected for i in range(count)]
