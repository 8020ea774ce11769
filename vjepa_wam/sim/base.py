"""The simulator adapter interface, the environment registry and the one episode loop shared by every suite.

Everything here is plain Python + numpy: a worker process may run another interpreter (LIBERO needs
robosuite 1.4, RoboCasa-GR1 robosuite 1.5), so nothing that crosses a process boundary is a torch object.

* :class:`SimEnv` is the adapter every suite implements (``reset``/``step``/``close`` plus a class method
  listing the suite's evaluation episodes).  ``step(action, render)`` is told whether the policy will look
  at the frame after this action, so MuJoCo renders only the frames that are used (a CPU render costs
  20-100 ms per camera, a physics step 5-20 ms).
* :func:`run_episode` is the protocol loop: settling steps with the neutral action, then decision steps
  where the policy gets the current frame and the frame ``past_offset`` env steps earlier, executes
  ``exec_steps`` actions of each chunk (gripper binarized if the suite says so), and stops at success or
  ``max_steps`` policy steps.  How chunks are executed (synchronously, or asynchronously under a simulated
  inference delay, with ensembling, filtering or real-time chunking) is ``vjepa_wam.control``'s.
* The registry maps a suite name to ``"module:Class"`` so workers build their simulator lazily from a
  picklable description, and importing this package never imports a simulator.

Shape letters: K action-chunk steps, A action dims, S state dims, H/W pixels.
"""

from __future__ import annotations

import abc
import difflib
import importlib
import importlib.util
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from vjepa_wam.control.config import ControlConfig
from vjepa_wam.control.executor import ChunkExecutor, action_jerk
from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.core.registry import Registry


# -- data passed between simulator, worker and policy -------------------------------------------------
@dataclass(frozen=True)
class EnvSpec:
    """Static facts about one suite's protocol, read by the episode loop and by the policy side.

    Args:
        cameras: view names of the observation images, in the model's view order; they are the dataset's view
            names (``agentview``, ``wrist``, ``ego_view``), each adapter maps them to its simulator cameras.
        image_size: side (pixels) of the square images in :class:`Observation`.
        model_size: side the model's encoder expects (its preprocessing contract resizes to it).
        state_dim: proprioceptive state dims S (raw, un-normalized).
        action_dim: action dims A.
        max_steps: policy steps per episode (settling steps not counted).
        exec_steps: actions executed from each predicted chunk before replanning.
        past_offset: env steps between the past frame and the current frame of a request: at most
            ``exec_steps`` (a frame of the chunk being executed), or a multiple of it (an earlier decision's frame,
            so replanning can be more frequent than the model's frame stride).
        settle_steps: steps with ``settle_action`` after reset, before the first decision.
        settle_action: the neutral action used while settling (length A), or None when settle_steps is 0.
        binarize_gripper: map the gripper command to -1/+1 by its sign before stepping.
        gripper_index: index of the gripper command in the action vector.
        fps: control frequency in Hz (videos, sanity checks against the dataset's fps).
    """

    cameras: tuple[str, ...]
    image_size: int
    model_size: int
    state_dim: int
    action_dim: int
    max_steps: int
    exec_steps: int
    past_offset: int
    settle_steps: int = 0
    settle_action: tuple[float, ...] | None = None
    binarize_gripper: bool = False
    gripper_index: int = -1
    fps: int = 20

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("EnvSpec.cameras is empty: a policy needs at least one camera")
        if self.exec_steps < 1 or self.max_steps < 1:
            raise ValueError(f"EnvSpec needs exec_steps >= 1 and max_steps >= 1, got {self.exec_steps}, "
                             f"{self.max_steps}")
        if self.past_offset < 0 or (self.past_offset > self.exec_steps and self.past_offset % self.exec_steps):
            # The past frame of the next decision falls inside the chunk being executed, or is an earlier
            # decision's frame (rendered for it and kept).
            raise ValueError(f"EnvSpec.past_offset={self.past_offset} must be in [0, exec_steps={self.exec_steps}] "
                             f"or a multiple of exec_steps")
        if self.settle_steps and (self.settle_action is None or len(self.settle_action) != self.action_dim):
            raise ValueError(f"EnvSpec.settle_action must have action_dim={self.action_dim} entries when settling")


@dataclass
class Observation:
    """What a simulator renders at one step (never privileged simulator state): its output, not a request.
    :func:`run_episode` turns two of them (the past and the current frame) into the one request type,
    :class:`vjepa_wam.policy.request.PolicyRequest`.

    Args:
        images: camera -> (H, W, 3) uint8, in the model's orientation (LIBERO: rotated 180 degrees).
        state: (S,) float32 raw proprioception.
        instruction: the task instruction.
    """

    images: dict[str, np.ndarray]
    state: np.ndarray
    instruction: str


class Policy(Protocol):
    """Lives in the trainer process and answers all pending requests in one batched forward pass."""

    def act(self, requests: list[PolicyRequest]) -> list[np.ndarray]:
        """Returns one (K, A) raw (denormalized) action chunk per request, K >= the suite's exec_steps."""
        ...


@dataclass
class EpisodeSpec:
    """One evaluation episode, picklable and JSON-able.

    Args:
        episode_id: unique id, stable across runs (resume and shard merging key on it).
        suite: suite name used in the result tables (e.g. ``libero_spatial``).
        task: task name within the suite.
        category: perturbation category (LIBERO-Plus), "" elsewhere.
        seed: simulator seed passed to ``reset``.
        init_state: index of a fixed initial state (LIBERO), None when the suite has none.
        env_kwargs: per-episode constructor arguments merged over the evaluation's ``env_kwargs``.
    """

    episode_id: str
    suite: str
    task: str
    category: str = ""
    seed: int | None = None
    init_state: int | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeSpec:
        return cls(**dict(data))


@dataclass
class EpisodeOutcome:
    """What one episode produced.

    Args:
        success: the simulator's success flag was raised.
        steps: policy steps executed (settling steps not counted).
        reason: why the episode failed ("" on success).
        instruction: the instruction the policy saw.
        video_THWC: uint8 frames of the cameras side by side, when recorded.
        jerk: mean |second difference| of the executed continuous action dims (None under 3 steps).
    """

    success: bool
    steps: int
    reason: str
    instruction: str
    video_THWC: np.ndarray | None = None
    jerk: float | None = None


# -- the adapter interface ----------------------------------------------------------------------------
class SimEnv(abc.ABC):
    """One simulator instance behind the common protocol.  Subclasses set ``self.spec`` in ``__init__``."""

    spec: EnvSpec

    def __new__(cls, *args: Any, **kwargs: Any) -> SimEnv:
        load_llvm_users_in_order()  # before any subclass opens its GL context
        return super().__new__(cls)

    @abc.abstractmethod
    def reset(self, seed: int | None = None, init_state: int | None = None, render: bool = True) -> Observation | None:
        """Starts an episode; returns the observation when ``render`` is True, else None."""

    @abc.abstractmethod
    def step(self, action: np.ndarray, render: bool = True) -> tuple[Observation | None, bool]:
        """Executes one (A,) action; returns (observation if ``render`` else None, success flag)."""

    def close(self) -> None:  # noqa: B027 (a default: a simulator holding nothing to release keeps it)
        """Releases the simulator (GL contexts, files)."""

    @classmethod
    @abc.abstractmethod
    def episodes(
        cls, tasks: Sequence[str] | None = None, episodes_per_task: int | None = None, **options: Any
    ) -> list[EpisodeSpec]:
        """The suite's evaluation episodes (all tasks when ``tasks`` is None, the protocol's count by default)."""


def select_tasks(available: Sequence[str], requested: Sequence[str | int] | None, what: str) -> list[int]:
    """Indices of the requested tasks (by index or by name) in ``available``; all when None."""
    if requested is None:
        return list(range(len(available)))
    indices = []
    for item in requested:
        text = str(item)
        if text.isdigit() and int(text) < len(available):
            indices.append(int(text))
        elif text in available:
            indices.append(list(available).index(text))
        else:
            close = difflib.get_close_matches(text, [str(a) for a in available], n=3)
            raise ValueError(f"unknown {what} task {text!r}; expected an index < {len(available)} or a name"
                             + (f" (closest: {close})" if close else ""))
    return indices


# -- registry -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EnvEntry:
    """A registered suite: the adapter class path and default options of its episode listing."""

    target: str
    listing: Mapping[str, Any]


_REGISTRY: Registry[EnvEntry] = Registry("sim env")


def register_env(name: str, target: str, **listing_defaults: Any) -> None:
    """Registers ``name`` -> ``"package.module:Class"`` (imported only when used)."""
    if ":" not in target:
        raise ValueError(f"sim env target {target!r} must look like 'package.module:Class'")
    _REGISTRY.register(name, EnvEntry(target, dict(listing_defaults)))


def available_envs() -> list[str]:
    return _REGISTRY.names()


def env_entry(name: str) -> EnvEntry:
    """The registry entry of ``name``; a ``module:Class`` string is accepted as an unregistered adapter."""
    if ":" in name and name not in _REGISTRY:
        return EnvEntry(name, {})
    return _REGISTRY.get(name)


def load_target(target: str) -> type[SimEnv]:
    module_name, _, attr = target.partition(":")
    cls = getattr(importlib.import_module(module_name), attr, None)
    if not (isinstance(cls, type) and issubclass(cls, SimEnv)):
        raise TypeError(f"sim env target {target!r} is not a SimEnv subclass")
    return cls


def make_env(name: str, **kwargs: Any) -> SimEnv:
    """Builds the simulator of a registered suite (or of a ``module:Class`` target)."""
    return load_target(env_entry(name).target)(**kwargs)


def list_episodes(
    name: str, tasks: Sequence[str] | None = None, episodes_per_task: int | None = None, **options: Any
) -> list[EpisodeSpec]:
    """The evaluation episodes of a registered suite; ``options`` override the entry's listing defaults."""
    entry = env_entry(name)
    return load_target(entry.target).episodes(tasks=tasks, episodes_per_task=episodes_per_task,
                                              **{**entry.listing, **options})


for _suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
    register_env(_suite, "vjepa_wam.sim.libero:LiberoEnv", suites=(_suite,))
register_env("libero", "vjepa_wam.sim.libero:LiberoEnv",
             suites=("libero_spatial", "libero_object", "libero_goal", "libero_10"))
register_env("libero_plus", "vjepa_wam.sim.libero_plus:LiberoPlusEnv")
register_env("robocasa_gr1", "vjepa_wam.sim.robocasa_gr1:RoboCasaGR1Env")
register_env("demo", "vjepa_wam.sim.demo:DemoEnv")
register_env("demo_shift", "vjepa_wam.sim.demo:DemoEnv", categories="all")  # LIBERO-Plus's seven shift categories


# -- the episode loop -----------------------------------------------------------------------------------
def load_llvm_users_in_order() -> None:
    """Load triton's ``libtriton`` (when installed) before a simulator opens a GL context.

    Mesa's llvmpipe (MuJoCo's GL on a CPU) and ``libtriton`` (imported by ``torch._dynamo``, e.g. through
    ``torchvision.ops`` or a policy's first ``torch.compile``) each carry their own LLVM; loading ``libtriton``
    after Mesa's LLVM is in the process segfaults, the other order works.  :class:`SimEnv` calls this before
    any adapter is built, so a script may create an env first and load a policy after it.
    """
    if importlib.util.find_spec("triton") is not None:
        importlib.import_module("triton._C.libtriton")


def _prepare_action(spec: EnvSpec, action_A: np.ndarray) -> np.ndarray:
    action_A = np.asarray(action_A, dtype=np.float64).copy()
    if spec.binarize_gripper:
        action_A[spec.gripper_index] = 1.0 if action_A[spec.gripper_index] > 0 else -1.0
    return action_A


def _check_chunk(spec: EnvSpec, chunk_KA: np.ndarray, episode_id: str, min_steps: int) -> np.ndarray:
    chunk_KA = np.asarray(chunk_KA, dtype=np.float64)
    if chunk_KA.ndim != 2 or chunk_KA.shape[1] != spec.action_dim or chunk_KA.shape[0] < min_steps:
        raise ValueError(f"episode {episode_id}: policy returned actions of shape {chunk_KA.shape}; expected "
                         f"(K >= {min_steps} (exec_steps={spec.exec_steps} plus the control delay), "
                         f"action_dim={spec.action_dim})")
    if not np.isfinite(chunk_KA).all():
        raise ValueError(f"episode {episode_id}: policy returned non-finite actions")
    return chunk_KA


def _video_frame(obs: Observation, cameras: Sequence[str]) -> np.ndarray:
    return np.concatenate([obs.images[c] for c in cameras], axis=1)


def run_episode(
    env: SimEnv,
    episode: EpisodeSpec,
    act: Callable[[PolicyRequest], np.ndarray],
    record_video: bool = False,
    video_stride: int = 1,
    control: ControlConfig | None = None,
) -> EpisodeOutcome:
    """Runs one episode of ``env`` under its spec's protocol, asking ``act`` for each action chunk.

    Frame t is the observation after t policy steps (frame 0 follows the settling steps).  A decision at t
    sends frames (t - past_offset clamped to 0, t); the env renders only those frames (and every
    ``video_stride``-th frame when recording a video).  ``control`` (default: ``sync``) says how chunks are
    executed (:class:`vjepa_wam.control.ChunkExecutor`): with an inference delay of d steps, ``act`` is called
    with the observation of step t and its chunk takes over at step t + d, the previous plan running meanwhile
    (the simulator does not wait, except for the first chunk).
    """
    spec = env.spec
    executor = ChunkExecutor(control or ControlConfig(), spec.exec_steps, spec.fps)
    decisions = executor.request_steps(spec.max_steps)
    needed = {*decisions, *(max(d - spec.past_offset, 0) for d in decisions)}
    obs = env.reset(seed=episode.seed, init_state=episode.init_state,
                    render=spec.settle_steps == 0)
    for i in range(spec.settle_steps):
        obs, _ = env.step(_prepare_action(spec, np.asarray(spec.settle_action)), render=i == spec.settle_steps - 1)
    assert obs is not None, "the env returned no observation for the first frame"
    frames: dict[int, dict[str, np.ndarray]] = {0: obs.images}
    video = [_video_frame(obs, spec.cameras)] if record_video else []
    executed: list[np.ndarray] = []
    pending_KA: np.ndarray | None = None
    t, success = 0, False
    while t < spec.max_steps and not success:
        if pending_KA is not None and t == executor.takeover_step():  # the simulated delay is exact
            executor.receive(pending_KA, t)
            pending_KA = None
        if executor.due(t):
            past = frames[max(t - spec.past_offset, 0)]
            request = PolicyRequest(
                frames={c: np.stack([past[c], obs.images[c]]) for c in spec.cameras},
                state=np.asarray(obs.state, dtype=np.float32), instruction=obs.instruction,
                episode_id=episode.episode_id, prefix=executor.prefix(t))
            pending_KA = _check_chunk(spec, act(request), episode.episode_id, executor.min_chunk)
            executor.sent(t)
            frames = {k: v for k, v in frames.items() if k >= t + executor.horizon - spec.past_offset}
            if executor.takeover_step() == t:  # sync, and the first chunk: the world waits
                executor.receive(pending_KA, t)
                pending_KA = None
        action_A = _prepare_action(spec, executor.action(t))
        executed.append(action_A)
        t += 1
        want_video = record_video and t % video_stride == 0
        step_obs, success = env.step(action_A, render=t in needed or want_video)
        if step_obs is not None:
            obs = step_obs
            if t in needed:
                frames[t] = step_obs.images
            if want_video:
                video.append(_video_frame(step_obs, spec.cameras))
    gripper = spec.gripper_index % spec.action_dim if spec.binarize_gripper else None
    continuous = [i for i in range(spec.action_dim) if i != gripper]  # a binary command's flips are not jerk
    return EpisodeOutcome(bool(success), t, "" if success else "max_steps", obs.instruction,
                          np.stack(video) if video else None, action_jerk(np.stack(executed)[:, continuous]))


# -- small shared helpers --------------------------------------------------------------------------------
def quat_xyzw_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a unit quaternion in (x, y, z, w) order, as robosuite/LIBERO compute the state."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0, abs_tol=1e-12):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(w) / den


class CameraGate:
    """Lets a robosuite environment render its camera observables only on the steps that need them.

    robosuite samples camera observables inside ``env.step`` (at the first physics substep of the control
    step) through a sensor function.  The gate wraps those sensors: when closed they return a blank image
    of the right shape, when open the original render.  Frames that are rendered are therefore bit-identical
    to an always-rendering environment (checked in tests), and wrappers that post-process observations
    (LIBERO-Plus sensor noise) still see them.  robosuite rebuilds its observables on a hard reset, so
    :meth:`install` must follow every ``reset``.

    Args:
        env: the robosuite environment (``MujocoEnv``).
        observable_names: camera observables to gate, e.g. ``agentview_image``.
    """

    def __init__(self, env: Any, observable_names: Sequence[str]) -> None:
        self.env, self.names, self.open = env, tuple(observable_names), True

    def install(self) -> None:
        for name in self.names:
            # robosuite exposes no public getter for an observable's sensor; `_observables` is its registry.
            observable = self.env._observables[name]
            original = observable._sensor
            blank = np.zeros(observable._data_shape, dtype=np.uint8)

            def gated(obs_cache: dict, original: Callable = original, blank: np.ndarray = blank) -> np.ndarray:
                return original(obs_cache) if self.open else blank

            gated.__modality__ = original.__modality__  # type: ignore[attr-defined]
            self.env.modify_observable(name, "sensor", gated)
