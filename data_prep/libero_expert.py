"""Scripted-expert demonstrations in the real LIBERO simulator, written in LIBERO's original HDF5 layout.

The expert (:class:`PickPlaceExpert`) solves LIBERO's pick-and-place tasks whose goal is ``(In OBJECT
CONTAINER_contain_region)`` (every ``libero_object`` task): a waypoint plan over the simulator's object poses
(above the object, down, close, lift, above the container, open), executed through LIBERO's own OSC_POSE
controller and its action scaling (a delta of 1 is 5 cm / 0.5 rad).  It reads privileged state (object poses);
the learned policy never does: it only gets what the demonstrations store, LIBERO's observations.

Each demonstration is made the way LIBERO made its own (``scripts/create_dataset.py``):

1. a scene: LIBERO's reset, then every object placed uniformly in the region its BDDL file puts it in
   (:func:`draw_scene`, seeded by the scene seed), then the protocol's 10 settling steps (open gripper, no
   motion) so that the scene is at rest as at evaluation;
2. the expert acts without rendering and its flattened MuJoCo states and actions are kept (the raw demonstration);
   failed attempts are dropped (counted in the summary);
3. the raw demonstration is played back from its first state with the cameras on, and stored as
   ``create_dataset.py`` stores it: ``states[t]`` before action ``t``, every ``obs/*[t]`` the observation
   *returned by* ``env.step(actions[t])`` (after it), the first 5 steps dropped (its ``cap_index``: the force
   sensor settles), images as robosuite renders them (upside down, OpenGL convention).  A playback that does not
   end in success is dropped too.

Per file (``<out>/<task name>_demo.hdf5``, the task name being the BDDL file stem, as in LIBERO's datasets)::

    data            attrs: env_name, problem_info (JSON), macros_image_convention, bddl_file_name,
                           bddl_file_content, env_args (JSON), num_demos, total
    data/demo_i     attrs: num_samples, init_state, seed (the scene's)     [LIBERO also stores model_file]
    data/demo_i/{actions (T, 7), states (T, S), robot_states (T, 9), rewards (T,), dones (T,)}
    data/demo_i/obs/{agentview_rgb, eye_in_hand_rgb (T, H, W, 3) uint8, gripper_states (T, 2),
                     joint_states (T, 7), ee_states (T, 6), ee_pos (T, 3), ee_ori (T, 3)}

``vjepa-wam-prep libero-hdf5`` converts these files with the command it converts LIBERO's own files with (it
measures the alignment from ``obs/joint_states`` against ``states`` and rotates the frames).

Resumable: every finished attempt (success or not) is kept under ``<out>/.parts/<task>/`` (one atomic ``.npz``
per scene seed); a file is written once its task has ``demos`` successes, and ``libero_expert.json`` last.

CLI: ``python -m data_prep.libero_expert --out DIR --suite libero_object --tasks 0 5 --demos 50 --image-size 64``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vjepa_wam.core.io import atomic_path, write_json_atomic

CAP_INDEX = 5  # create_dataset.py: the first 5 played-back steps are not stored
POS_SCALE = 0.05  # OSC_POSE output_max for translation (m per unit action), LIBERO's controller config
ROT_SCALE = 0.5  # ... for rotation (rad per unit action)
OPEN, CLOSE = -1.0, 1.0
SCENE_SEED0 = 1000  # demonstration scenes: seeds 1000, 1001, ... (evaluation uses the fixed init states)


@dataclass(frozen=True)
class Waypoint:
    name: str
    offset: tuple[float, float, float]  # from the anchor body's position
    anchor: str  # 'object' | 'container' | 'lift'
    gripper: float
    tolerance: float = 0.01
    hold: int = 0  # steps to stay once reached (gripper closing/opening)
    max_steps: int = 80


class PickPlaceExpert:
    """A waypoint expert for ``(In OBJECT CONTAINER_contain_region)`` goals, over the simulator's poses.

    Args:
        env: a :class:`vjepa_wam.sim.libero.LiberoEnv`.
        gain: proportional gain from position error (m) to action units.
    """

    PLAN = (
        Waypoint("above_object", (0.0, 0.0, 0.08), "object", OPEN, tolerance=0.02),
        Waypoint("grasp", (0.0, 0.0, 0.0), "object", OPEN, tolerance=0.012, max_steps=30),
        Waypoint("close", (0.0, 0.0, 0.0), "object", CLOSE, tolerance=1.0, hold=8),
        Waypoint("lift", (0.0, 0.0, 0.24), "lift", CLOSE, tolerance=0.02),
        Waypoint("above_container", (0.0, 0.0, 0.22), "container", CLOSE, tolerance=0.02),
        Waypoint("release", (0.0, 0.0, 0.22), "container", OPEN, tolerance=1.0, hold=6),
    )

    def __init__(self, env: Any, gain: float = 20.0) -> None:
        goal = env._env.env.parsed_problem["goal_state"]
        if len(goal) != 1 or goal[0][0].lower() != "in" or not goal[0][2].endswith("_contain_region"):
            raise ValueError(f"{env.suite} task {env.task_id}: goal {goal} is no single (In OBJECT CONTAINER_contain_"
                             "region); the pick-and-place expert solves only those (every libero_object task)")
        self.env, self.gain = env, gain
        self.object, self.container = goal[0][1], goal[0][2].removesuffix("_contain_region")
        self.reset()

    def reset(self) -> None:
        self.phase, self.steps_in_phase, self.held, self.lift_xy = 0, 0, 0, None
        self._target_rot = None

    def grasp_yaw(self, finger_axis_xy: np.ndarray) -> float:
        """The yaw (about world z, of 0, 45, 90, 135 degrees) that turns the fingers' closing axis farthest from
        the objects within 15 cm of the target: the open fingers then come down beside no neighbour."""
        target = self._body(self.object)[:2]
        others = [self._body(n)[:2] - target for n in self.env._env.env.obj_body_id if n != self.object]
        near = [o for o in others if np.linalg.norm(o) < 0.15]
        if not near:
            return 0.0
        best, best_clearance = 0.0, -1.0
        for yaw in np.deg2rad([0.0, 45.0, 90.0, 135.0]):
            c, s = np.cos(yaw), np.sin(yaw)
            fx, fy = finger_axis_xy
            axis = np.array([c * fx - s * fy, s * fx + c * fy])
            axis = axis / np.linalg.norm(axis)
            clearance = min(abs(axis[0] * o[1] - axis[1] * o[0]) for o in near)  # distance from the finger line
            if clearance > best_clearance + 1e-6:
                best, best_clearance = float(yaw), clearance
        return best

    def fix_yaw(self) -> None:
        """Chooses the hand's turn for the grasp (:meth:`grasp_yaw`) from the poses of now; the fingers close along the
        hand's y axis (column 1 of its rotation)."""
        rot = self._eef()[1]
        yaw = self.grasp_yaw(rot[:2, 1])
        c, s = np.cos(yaw), np.sin(yaw)
        self._target_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ rot

    @property
    def waypoint(self) -> Waypoint | None:
        return None if self.done else self.PLAN[self.phase]

    @property
    def done(self) -> bool:
        return self.phase >= len(self.PLAN)

    def _body(self, name: str) -> np.ndarray:
        e = self.env._env.env
        return np.array(e.sim.data.body_xpos[e.obj_body_id[name]])

    def _eef(self) -> tuple[np.ndarray, np.ndarray]:
        e = self.env._env.env
        site = e.robots[0].eef_site_id
        return np.array(e.sim.data.site_xpos[site]), np.array(e.sim.data.site_xmat[site]).reshape(3, 3)

    def _goal(self, wp: Waypoint, eef: np.ndarray) -> np.ndarray:
        if wp.anchor == "object":
            return self._body(self.object) + wp.offset
        if wp.anchor == "container":
            return self._body(self.container) + wp.offset
        if self.lift_xy is None:
            self.lift_xy = eef[:2].copy()
        return np.array([*self.lift_xy, 0.0]) + wp.offset

    def action(self) -> np.ndarray:
        """The next 7-d OSC_POSE delta action (translation, axis-angle rotation, gripper)."""
        from robosuite.utils.transform_utils import mat2quat, quat2axisangle

        eef, rot = self._eef()
        if self._target_rot is None:
            self.fix_yaw()
        if self.done:
            return np.array([0, 0, 0, 0, 0, 0, OPEN])
        wp = self.PLAN[self.phase]
        error = self._goal(wp, eef) - eef
        self.steps_in_phase += 1
        if np.linalg.norm(error) < wp.tolerance or self.steps_in_phase > wp.max_steps:
            self.held += 1
            if self.held > wp.hold:
                self.phase, self.steps_in_phase, self.held = self.phase + 1, 0, 0
        delta_rot = quat2axisangle(mat2quat(self._target_rot @ rot.T))
        translation = np.clip(self.gain * error, -1.0, 1.0) if wp.tolerance < 1.0 else np.zeros(3)
        rotation = np.clip(2.0 * delta_rot / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([translation, rotation, [wp.gripper]])


def _settle(env: Any) -> None:
    for _ in range(env.spec.settle_steps):
        env.step(np.asarray(env.spec.settle_action), render=False)


def draw_scene(env: Any, rng: np.random.Generator) -> dict[str, list[float]]:
    """Places every object uniformly in its BDDL ``:init`` region (``(On OBJECT REGION)``, the region's
    ``:ranges`` box on the floor), keeping its height and orientation; returns object -> [x, y].

    LIBERO 0.1.1's own samplers put every ``libero_object`` object at its region's centre on every reset (measured:
    the same positions for any seed), and its fixed init states move only the basket (by up to 3 cm): the
    demonstrations' scenes are drawn from the regions the task defines instead.
    """
    e = env._env.env
    regions = e.parsed_problem["regions"]
    placed = {}
    for fact in e.parsed_problem["initial_state"]:
        if len(fact) != 3 or fact[0].lower() != "on" or fact[1] not in e.objects_dict:
            continue
        region = regions.get(fact[2])
        if region is None or not region.get("ranges"):
            continue
        x0, y0, x1, y1 = region["ranges"][int(rng.integers(len(region["ranges"])))]
        joint = e.objects_dict[fact[1]].joints[-1]
        qpos = np.array(e.sim.data.get_joint_qpos(joint))
        qpos[:2] = rng.uniform([x0, y0], [x1, y1])
        e.sim.data.set_joint_qpos(joint, qpos)
        placed[fact[1]] = [float(v) for v in qpos[:2]]
    e.sim.forward()
    return placed


YAW_CHOICES = ("scene", "nominal")
SCENE_CHOICES = ("drawn", "reset")
NOISY_WAYPOINTS = {"above_object": 1.0, "grasp": 0.5, "lift": 1.0, "above_container": 1.0}  # noise scale per phase
LABEL_CHOICES = ("executed", "expert")
# attempts kept before settings were recorded
LEGACY_SETTINGS = {"noise": 0.0, "yaw": "scene", "scenes": "drawn", "labels": "executed", "correlation": 0.0}


def check_settings(noise: float, yaw: str, scenes: str, labels: str = "executed",
                   correlation: float = 0.0) -> dict[str, Any]:
    """The expert's settings as one record, or one error naming the bad one."""
    if (yaw not in YAW_CHOICES or scenes not in SCENE_CHOICES or labels not in LABEL_CHOICES or noise < 0
            or not 0.0 <= correlation < 1.0):
        raise ValueError(f"noise={noise}, yaw={yaw!r}, scenes={scenes!r}, labels={labels!r}, "
                         f"correlation={correlation}: expected noise >= 0 (a standard deviation in action units), "
                         f"yaw in {YAW_CHOICES}, scenes in {SCENE_CHOICES}, labels in {LABEL_CHOICES}, "
                         "0 <= correlation < 1")
    return {"noise": noise, "yaw": yaw, "scenes": scenes, "labels": labels, "correlation": correlation}


def run_expert(env: Any, *, seed: int | None = None, init_state: int | None = None,
               max_steps: int | None = None, noise: float = 0.0, yaw: str = "scene",
               scenes: str = "drawn", labels: str = "executed", correlation: float = 0.0) -> dict[str, Any]:
    """One expert attempt without rendering: a scene (``scenes="drawn"``: drawn by :func:`draw_scene` under
    ``seed``; ``"reset"``: LIBERO's own reset under ``seed``, which puts every ``libero_object`` object at its
    region's centre; or the fixed init state ``init_state``), the protocol's settling steps, then the expert until
    success or ``max_steps`` (the suite's).

    ``noise``: the standard deviation of Gaussian noise added to the translation the expert commands (in action
    units, a unit being 5 cm) while it moves (half of it on the descent to the grasp, none while the gripper closes
    or opens); the noisy action is the one executed and recorded, so the demonstrations hold the expert's
    corrections from states off its own path, as a human's do.  ``correlation``: 0 draws the noise afresh every
    step (white: the controller averages it out, the runs stay within millimetres of one path); rho in (0, 1) makes
    it a unit Ornstein-Uhlenbeck process ``u_t = rho u_(t-1) + sqrt(1 - rho^2) e_t`` scaled by ``noise``, a push that
    lasts about ``1 / (1 - rho)`` steps and moves the arm centimetres off the path, from where the expert brings it
    back.  ``labels``: what a demonstration stores as its
    action: ``"executed"``, the noisy command the simulator ran, or ``"expert"``, the expert's own command before the
    noise (DART's labels: the states are those of the noisy run, the action is the correction the expert would make
    there; the executed commands are kept as ``executed_actions``).  ``yaw``: ``"scene"`` turns the hand by what the
    drawn scene needs (:meth:`PickPlaceExpert.grasp_yaw`), ``"nominal"`` by what the task's layout before the draw
    (every object at its region's centre) needs: one turn per task instead of one that flips between scenes.

    Returns ``{"success", "states" (T + 1, S) flattened MuJoCo states (the last after the final action),
    "actions" (T, 7) executed, "labels" (T, 7) the actions to store, "steps"}``.
    """
    check_settings(noise, yaw, scenes, labels, correlation)
    env.reset(seed=seed if seed is not None else env.protocol.seed, init_state=init_state, render=False)
    expert = PickPlaceExpert(env)
    if yaw == "nominal":
        expert.fix_yaw()
    if init_state is None and scenes == "drawn":
        draw_scene(env, np.random.default_rng(seed))
    _settle(env)
    rng = np.random.default_rng([seed if seed is not None else init_state, 1])
    sim = env.sim
    states, actions, stored, success = [sim.get_state().flatten()], [], [], False
    push = rng.normal(size=3) if correlation > 0 else None  # the unit OU process, started stationary
    for _ in range(max_steps or env.spec.max_steps):
        scale = NOISY_WAYPOINTS.get(getattr(expert.waypoint, "name", ""), 0.0) * noise
        command = expert.action()
        action = command.copy()
        if push is not None:
            push = correlation * push + math.sqrt(1.0 - correlation**2) * rng.normal(size=3)
            if scale > 0:
                action[:3] = np.clip(action[:3] + scale * push, -1.0, 1.0)
        elif scale > 0:
            action[:3] = np.clip(action[:3] + rng.normal(0.0, scale, 3), -1.0, 1.0)
        _, success = env.step(action, render=False)
        actions.append(action)
        stored.append(command if labels == "expert" else action)
        states.append(sim.get_state().flatten())
        if success:
            break
    return {"success": bool(success), "states": np.stack(states), "actions": np.stack(actions),
            "labels": np.stack(stored), "steps": len(actions)}


def play_back(env: Any, states: np.ndarray, actions: np.ndarray, labels: np.ndarray | None = None) -> dict[str, Any]:
    """Plays a raw demonstration back from ``states[0]`` with the cameras on, recorded as LIBERO's
    ``create_dataset.py`` records it (module docstring); returns the arrays of one ``data/demo_i``.  With ``labels``
    (the expert's commands before the noise), those are stored as ``actions`` and the executed ones as
    ``executed_actions``."""
    from robosuite.utils.transform_utils import quat2axisangle

    raw = env._env
    raw.set_init_state(states[0])
    env._gate.open = True
    rec: dict[str, list] = {k: [] for k in ("states", "actions", "agentview_rgb", "eye_in_hand_rgb", "gripper_states",
                                            "joint_states", "ee_states", "robot_states")}
    if labels is not None:
        rec["executed_actions"] = []
    done = False
    for j, action in enumerate(actions):
        state = env.sim.get_state().flatten()
        obs, _, done, _ = raw.step(np.asarray(action, dtype=np.float64))
        if j < CAP_INDEX:
            continue
        rec["states"].append(state)
        rec["actions"].append(action if labels is None else labels[j])
        if labels is not None:
            rec["executed_actions"].append(action)
        rec["agentview_rgb"].append(obs["agentview_image"])
        rec["eye_in_hand_rgb"].append(obs["robot0_eye_in_hand_image"])
        rec["gripper_states"].append(obs["robot0_gripper_qpos"])
        rec["joint_states"].append(obs["robot0_joint_pos"])
        rec["ee_states"].append(np.hstack([obs["robot0_eef_pos"], quat2axisangle(obs["robot0_eef_quat"])]))
        rec["robot_states"].append(raw.env.get_robot_state_vector(obs))
    out = {k: np.stack(v) for k, v in rec.items()}
    out["success"] = bool(done)
    out["drift"] = float(np.abs(out["states"][-1] - states[len(actions) - 1]).max())
    return out


def libero_file_attrs(env: Any) -> dict[str, str]:
    """The ``data`` group's attributes of a LIBERO file for ``env``'s task (as ``create_dataset.py`` sets them)."""
    import robosuite.macros as macros

    e = env._env.env
    bddl_file = str(e.bddl_file_name)
    problem = {"problem_name": e.parsed_problem["problem_name"], "domain_name": "robosuite",
               "language_instruction": " ".join(e.parsed_problem["language_instruction"])}
    env_kwargs = {"robots": ["Panda"], "controller_configs": e.robots[0].controller_config, "control_freq": 20,
                  "camera_names": ["robot0_eye_in_hand", "agentview"], "camera_heights": env.spec.image_size,
                  "camera_widths": env.spec.image_size, "bddl_file_name": bddl_file}
    return {
        "env_name": type(e).__name__, "problem_info": json.dumps(problem),
        "macros_image_convention": macros.IMAGE_CONVENTION, "bddl_file_name": bddl_file,
        "bddl_file_content": Path(bddl_file).read_text(),
        "env_args": json.dumps({"type": 1, "env_name": type(e).__name__, "problem_name": problem["problem_name"],
                                "bddl_file": bddl_file, "env_kwargs": env_kwargs}, default=str),
    }


def write_libero_file(path: Path, attrs: dict[str, str], demos: list[dict[str, Any]]) -> None:
    """``demos`` (from :func:`play_back`, with ``seed``) -> one HDF5 file in LIBERO's ``create_dataset.py`` layout,
    ``attrs`` (:func:`libero_file_attrs`) on its ``data`` group; written atomically."""
    import h5py

    with atomic_path(path) as temp, h5py.File(temp, "w") as handle:
        grp = handle.create_group("data")
        for key, value in attrs.items():
            grp.attrs[key] = value
        total = 0
        for i, demo in enumerate(demos):
            steps = len(demo["actions"])
            g = grp.create_group(f"demo_{i}")
            obs = g.create_group("obs")
            for key in ("gripper_states", "joint_states", "ee_states"):
                obs.create_dataset(key, data=demo[key])
            obs.create_dataset("ee_pos", data=demo["ee_states"][:, :3])
            obs.create_dataset("ee_ori", data=demo["ee_states"][:, 3:])
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(key, data=demo[key], compression="gzip", compression_opts=1)
            g.create_dataset("actions", data=demo["actions"])
            if "executed_actions" in demo:  # DART labels: the commands the simulator ran (beside LIBERO's keys)
                g.create_dataset("executed_actions", data=demo["executed_actions"])
            g.create_dataset("states", data=demo["states"])
            g.create_dataset("robot_states", data=demo["robot_states"])
            flags = (np.arange(steps) == steps - 1).astype(np.uint8)
            g.create_dataset("rewards", data=flags)
            g.create_dataset("dones", data=flags)
            g.attrs["num_samples"], g.attrs["init_state"] = steps, demo["states"][0]
            g.attrs["seed"] = int(demo["seed"])
            total += steps
        grp.attrs["num_demos"], grp.attrs["total"] = len(demos), total


def _save_part(path: Path, record: dict[str, Any]) -> None:
    with atomic_path(path) as temp, open(temp, "wb") as fh:
        np.savez(fh, **{k: np.asarray(v) for k, v in record.items()})


def _load_part(path: Path) -> dict[str, Any]:
    with np.load(path) as z:
        record = {k: z[k] for k in z.files}
    record["success"] = bool(record["success"])
    return record


def generate_task(out: Path, suite: str, task_id: int, demos: int, settings: dict[str, Any], image_size: int = 64,
                  max_attempts: int | None = None, log=print) -> dict[str, Any]:
    """Expert attempts on scenes ``SCENE_SEED0, +1, ...`` of one task until ``demos`` successes (or
    ``max_attempts``, default ``8 * demos``) under ``settings`` (:func:`check_settings`' record, the keyword
    arguments of :func:`run_expert`); writes ``<task>_demo.hdf5`` and returns the task's summary."""
    from vjepa_wam.sim.libero import LiberoEnv

    env = LiberoEnv(suite, task_id, image_size=image_size)
    env._env.env.hard_reset = False  # the scene is redrawn by draw_scene: no model rebuild (seconds) per attempt
    try:
        task = Path(env._env.env.bddl_file_name).stem
        parts = out / ".parts" / task
        parts.mkdir(parents=True, exist_ok=True)
        attempts, good, seconds = 0, [], 0.0
        for seed in range(SCENE_SEED0, SCENE_SEED0 + (max_attempts or 8 * demos)):
            if len(good) >= demos:
                break
            attempts += 1
            part = parts / f"scene_{seed}.npz"
            if part.is_file():
                record = _load_part(part)
            else:
                start = time.monotonic()
                raw = run_expert(env, seed=seed, **settings)
                record = {"success": raw["success"], "seed": seed, "expert_steps": raw["steps"]}
                if raw["success"]:
                    record |= play_back(env, raw["states"], raw["actions"],
                                        raw["labels"] if settings["labels"] == "expert" else None)
                    record["success"] = record["success"] and raw["success"]
                record["seconds"] = time.monotonic() - start
                _save_part(part, record)
                log(f"{task} scene {seed}: {'ok' if record['success'] else 'failed'} "
                    f"({int(record['expert_steps'])} steps, {float(record['seconds']):.1f} s)")
            seconds += float(record["seconds"])
            if record["success"]:
                good.append(record)
        path = out / f"{task}_demo.hdf5"
        write_libero_file(path, libero_file_attrs(env), good)
        return {"task": task, "suite": suite, "task_id": task_id, "language": env.instruction,
                "attempted": attempts, "succeeded": len(good), "expert_success": len(good) / max(attempts, 1),
                "max_playback_drift": max((float(d["drift"]) for d in good), default=0.0),
                "file": str(path), "mean_length": float(np.mean([len(d["actions"]) for d in good])) if good else 0.0,
                "seconds": round(seconds, 1)}
    finally:
        env.close()


def expert_on_init_states(suite: str, task_id: int, episodes: int = 50) -> dict[str, Any]:
    """The expert's own success on the task's fixed init states 0..episodes-1 (the evaluation's scenes)."""
    from vjepa_wam.sim.libero import LiberoEnv

    env = LiberoEnv(suite, task_id, image_size=16)
    try:
        outcomes = [run_expert(env, init_state=i)["success"] for i in range(episodes)]
    finally:
        env.close()
    return {"success": sum(outcomes) / len(outcomes), "episodes": len(outcomes),
            "outcomes": [bool(o) for o in outcomes]}


def generate(out: str | Path, suite: str, task_ids: Sequence[int], demos: int, image_size: int = 64,
             max_attempts: int | None = None, noise: float = 0.0, yaw: str = "scene",
             summary: bool = True, scenes: str = "drawn", labels: str = "executed",
             correlation: float = 0.0) -> dict[str, Any]:
    """Every task's file, then ``<out>/libero_expert.json`` (written last: it marks the set finished; not with
    ``summary=False``, for one of several processes that each make some of a set's tasks)."""
    from vjepa_wam.sim.worker import select_gl_backend

    os.environ.setdefault("MUJOCO_GL", select_gl_backend(sys.executable))
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    if demos < 1:
        raise ValueError(f"demos={demos}: expected >= 1 demonstrations per task")
    settings = check_settings(noise, yaw, scenes, labels, correlation)
    out = Path(out)
    marker = out / ".parts" / "expert.json"  # the attempts kept in one folder are of one expert: never mix two
    if marker.is_file():
        made = LEGACY_SETTINGS | json.loads(marker.read_text())  # a marker from before --scenes: drawn scenes
    else:
        made = LEGACY_SETTINGS if any((out / ".parts").glob("*/scene_*.npz")) else settings
    if made != settings:
        made_flags, asked_flags = (" ".join(f"--{k} {v}" for k, v in d.items()) for d in (made, settings))
        raise ValueError(f"{out / '.parts'}: its finished attempts were made with {made_flags}, not "
                         f"{asked_flags}; use another --out, or those settings")
    marker.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, settings)
    tasks = [generate_task(out, suite, t, demos, settings, image_size, max_attempts,
                           log=lambda m: print(m, flush=True)) for t in task_ids]
    result = {"suite": suite, "image_size": image_size, "demos_per_task": demos, "scene_seed0": SCENE_SEED0,
              "cap_index": CAP_INDEX, **settings, "tasks": tasks}
    if summary:
        write_json_atomic(out / "libero_expert.json", result)
    return result


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m data_prep.libero_expert", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="output folder for the HDF5 files")
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--tasks", type=int, nargs="+", default=[0, 5], help="task indices in the suite")
    ap.add_argument("--demos", type=int, default=50, help="successful demonstrations per task")
    ap.add_argument("--image-size", type=int, default=64, help="render side in pixels")
    ap.add_argument("--max-attempts", type=int, default=None, help="scenes tried per task (default 8 x demos)")
    ap.add_argument("--noise", type=float, default=0.0,
                    help="std of the Gaussian noise on the commanded translation while moving (action units)")
    ap.add_argument("--yaw", choices=YAW_CHOICES, default="scene",
                    help="the grasp's hand turn from the drawn scene or from the task's nominal layout")
    ap.add_argument("--scenes", choices=SCENE_CHOICES, default="drawn",
                    help="objects drawn uniformly in their BDDL regions, or placed by LIBERO's own reset")
    ap.add_argument("--correlation", type=float, default=0.0,
                    help="the noise's step-to-step correlation rho (0: white; e.g. 0.9: pushes lasting ~10 steps)")
    ap.add_argument("--labels", choices=LABEL_CHOICES, default="executed",
                    help="store the executed (noisy) commands as actions, or the expert's own (DART's labels)")
    ap.add_argument("--no-summary", action="store_true",
                    help="do not write libero_expert.json (one of several processes making one set's tasks)")
    args = ap.parse_args(argv)
    summary = generate(args.out, args.suite, args.tasks, args.demos, args.image_size, args.max_attempts,
                       args.noise, args.yaw, summary=not args.no_summary, scenes=args.scenes,
                       labels=args.labels, correlation=args.correlation)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
