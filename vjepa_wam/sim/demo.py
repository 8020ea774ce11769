"""The demo task of the embedded default: "reach the red cube" / "reach the green cube" on a CPU.

A Panda on a table (robosuite 1.4's ``Stack`` scene, its 4 cm red cube resized to the green one's 5 cm). Each cube
has its own row across the table (``ROW_X``: the red one farther from the camera, the green one nearer) and lies in
one of four cells along it (``CELL_Y``: 13 cm apart, +/-1 cm jitter, random yaw). The gripper starts at a random
point above the table behind both rows (``START_X``/``START_Y``, where the arm is placed at reset by inverse
kinematics, the gripper closed and at rest), so that neither the start state nor the direction the gripper has been
moving tells where the target is, and the arm never hides a cube from the front camera. The instruction names the
target, so a policy needs language (which cube, hence which row: a first-order signal a small model picks up early)
and vision (which of the four cells: across the image, where the front camera resolves it best, 13 cm is about 13 px
of the 64 px view). Seeds ``2k`` and ``2k + 1`` share one scene with the two targets: the same picture asks for two
different motions.

Success, read from the simulator: the gripper's tip enters the target's zone (within ``ZONE_RADIUS_M`` of
its centre horizontally, at most ``ZONE_HEIGHT_M`` above its top face) before it has reached anywhere else.
A reach elsewhere fails the episode and freezes the simulator until the step limit: a contact (table, either
cube: the fingers reach 6 cm sideways) or the tip below the zone's ceiling outside the zone.  So a policy must
commit to one cell.  The blind control (``blind=True``: black images) can only guess one, and the middle of a
row, where a blind plan heads, lies 6.5 cm from the nearest cell: outside the zone.  Without the ceiling rule
a blind control learnt to sweep along the row just above the cubes until it passed over the target (0.67 of
24, above the seeing policy); with six cells per cube in a 3 x 2 block, 10 cm apart, a blind plan for the
block's middle reached the middle cells (0.42 against 0.54).  With the default workspace floor, ``FLOOR_M``
above the table, only the cubes can be hit.
The expert moves towards the target and descends once within ``DESCENT_RADIUS_M`` of it (a cone about as wide
as the start is high): it comes down while it moves in, and is about 5 cm above the top when 3 cm from the
target's centre: 9-38 steps at 20 Hz; the limit is 80.  ``experiments.demo_gen --noise`` perturbs the executed
actions while recording the expert's clean ones (DART-style), so the demonstrations include recoveries.

Like LIBERO: 7-d OSC_POSE delta actions (the expert keeps the gripper closed, +1; rotation deltas 0),
8-d state = eef position (3) + axis-angle (3) + gripper qpos (2).  One 64 px view by default
(``agentview``, the camera moved closer above the table), optionally ``wrist`` (``robot0_eye_in_hand``).  Images
are upright (the GL render flipped vertically) in the observation and in the generated demonstrations.
Rendering skips reflections (llvmpipe renders them with an extra pass: 45 -> 19 ms per 64 px frame).

The episode's target is ``TARGETS[seed % 2]``: the listing gives each task its own seeds, disjoint from
the demonstration seeds (``EVAL_SEED_OFFSET``), and episode i of each task shares its scene.

The ``demo_shift`` suite evaluates the same task under LIBERO-Plus's seven categories of distribution shift
(``shift`` option; ``vjepa_wam.sim.shift`` defines them and their levels, ``vjepa_wam.sim.demo_shift`` applies them).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from vjepa_wam.sim.base import EnvSpec, EpisodeSpec, Observation, SimEnv, quat_xyzw_to_axis_angle, select_tasks
from vjepa_wam.sim.shift import CATEGORIES, LEVELS, Shift, shift_episodes

TARGETS = ("red", "green")
INSTRUCTIONS = {"red": "reach the red cube", "green": "reach the green cube"}
EVAL_SEED_OFFSET = 1_000_000
CAMERA_POSE = {"pos": (0.40, 0.0, 1.30), "look_at": (-0.03, 0.0, 0.83), "fovy": 55.0}
ROW_X = {"red": 0.0, "green": 0.13}  # each cube's row, relative to the table centre (+x: towards the camera)
CELL_Y = (-0.195, -0.065, 0.065, 0.195)  # the four cells along a row
CELLS = {colour: [(x, y) for y in CELL_Y] for colour, x in ROW_X.items()}
JITTER_M = 0.01
TABLE_TOP_Z = 0.8
DEMO_CAMERAS = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}  # view name -> robosuite camera
ZONE_RADIUS_M = 0.05  # success zone: horizontal distance of the gripper tip from the target centre
ZONE_HEIGHT_M = 0.03  # ... and height of the tip above the target's top face
GAIN = 1.0 / 0.02  # expert: full action when 2 cm or more from the goal
START_X, START_Y = (-0.15, 0.0), (-0.20, 0.20)  # random gripper start above the table, behind both rows
START = "ik"  # the start is placed by inverse kinematics (was: 20 unrendered controller steps, a fifth of an episode)
IK_TOLERANCE = 1e-7  # metres and radians: the start pose's largest error
IK_ITERATIONS = 50  # damped least squares converges in 3-4 from robosuite's home pose
# The closed fingers' joint positions: where 20 closing steps of the gripper left them (0.0007-0.0008 m in 6 resets).
CLOSED_FINGERS = (0.0007, -0.0007)
# expert: starts descending this far (horizontally) from the target; the start is about 14 cm above the cubes' tops.
# With 6 cm the tip arrived over the target 13 cm above its top and came down in place for about 8 steps, and the
# policies' failures were overshoots: they did not stop in time (docs/experiments.md, 2026-12-24).
DESCENT_RADIUS_M = 0.14
HOVER_M = 0.01  # expert: final height of the tip above the target's top face
FLOOR_M = 0.055  # workspace floor: the tip stays this far above the table (0.5 cm above the cubes)
CUBE_HALF_M = 0.025  # both cubes 5 cm (the scene's red cube is 4 cm: fewer pixels in the far row)
# The arm's links and its pedestal are drawn with their collision meshes (7k vertices) instead of their visual ones
# (341k): llvmpipe's cost of a frame is in the vertices, so a 64 px frame costs 12 ms instead of 31 here. The gripper
# keeps its visual meshes. Physics is unchanged (collision geoms collide as before; only their drawing group moves).
ARM_MESHES = "collision"
ARM_BODIES = ("robot0_link", "mount0_")
ARM_RGBA = (0.5, 0.5, 0.5, 1.0)  # the visual meshes' grey


def task_layout() -> dict[str, Any]:
    """The constants that define the task's scenes, start and expert (JSON types).

    ``experiments.demo_gen`` records them in ``demo_gen.json``, and ``experiments.demo`` refuses to reuse
    demonstrations recorded under another layout (they would train a policy on scenes it is not evaluated on).
    """
    layout = {"camera": CAMERA_POSE, "row_x": ROW_X, "cell_y": CELL_Y, "jitter_m": JITTER_M, "cube_half_m": CUBE_HALF_M,
              "start_x": START_X, "start_y": START_Y, "start": START, "zone_radius_m": ZONE_RADIUS_M,
              "zone_height_m": ZONE_HEIGHT_M, "floor_m": FLOOR_M, "gain": GAIN, "descent_radius_m": DESCENT_RADIUS_M,
              "hover_m": HOVER_M, "arm_meshes": ARM_MESHES}
    return json.loads(json.dumps(layout))  # tuples as lists: equal to what a JSON file reads back


def _look_at_quat(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from ``pos`` at ``target`` with world z up."""
    import mujoco

    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([right, up, -forward], axis=1).flatten())  # a camera looks along -z
    return quat


def _make_scene(control_hz: int, distractors: int = 0) -> Any:
    """robosuite's ``Stack`` scene with the demo's camera and cube sizes (``distractors`` extra boxes: the layout
    shift's scene, ``vjepa_wam.sim.demo_shift``)."""
    import robosuite
    from robosuite.controllers import load_controller_config

    controller = load_controller_config(default_controller="OSC_POSE")
    scene: dict[str, Any] = {"env_name": "Stack"}
    if distractors:
        from vjepa_wam.sim.demo_shift import distractor_scene

        scene = {"env_name": distractor_scene().__name__, "distractors": distractors}
    env = robosuite.make(**scene, robots="Panda", controller_configs=controller, has_renderer=False,
                         has_offscreen_renderer=True, use_camera_obs=False, control_freq=control_hz,
                         horizon=10_000, ignore_done=True, hard_reset=False, reward_shaping=False)
    model = env.sim.model
    camera = model.camera_name2id("agentview")
    pos = np.asarray(CAMERA_POSE["pos"])
    model.cam_pos[camera] = pos
    model.cam_quat[camera] = _look_at_quat(pos, np.asarray(CAMERA_POSE["look_at"]))
    model.cam_fovy[camera] = CAMERA_POSE["fovy"]
    for cube in (env.cubeA, env.cubeB):
        _resize_cube(model, cube, CUBE_HALF_M)
    return env


def _resize_cube(model: Any, cube: Any, half: float) -> None:
    """Sets a robosuite ``BoxObject`` cube's half-size in the compiled model (collision and visual geoms, with
    their bounding sphere and box, so that collision detection sees the new size) and on the object itself."""
    for name in [*cube.contact_geoms, *cube.visual_geoms]:
        geom = model.geom_name2id(name)
        model.geom_size[geom] = half
        model.geom_rbound[geom] = half * np.sqrt(3.0)
        model.geom_aabb[geom, 3:] = half
    cube.size = [half] * 3


class DemoEnv(SimEnv):
    """The two-cube reach task.

    Args:
        cameras: rendered views (``agentview``; add ``wrist`` for the wrist camera).
        image_size: square render side in pixels.
        max_steps: policy-step limit.
        exec_steps: actions executed per predicted chunk.
        past_offset: env steps between the past and current frame of a request.
        blind: return black images (the blind control); nothing is rendered.
        random_start: start the gripper at a random point above the table (False: robosuite's home pose).
        floor: a workspace floor ``FLOOR_M`` above the table (z actions that would go below are raised).
        cull: skip drawing geoms wholly outside the camera's view (identical frames, about 12% cheaper here).
            The arm and its pedestal are always drawn with their collision meshes (``ARM_MESHES``).
        shift: a distribution shift (``vjepa_wam.sim.shift.Shift.to_dict()``: category, level, seed) drawn anew for
            each episode from its seed (``vjepa_wam.sim.demo_shift``); None: the task as trained.
        distractors: extra boxes in the scene, resting off the table unless moved (``editor``, the pretraining
            corpus); a layout shift brings its own.
    """

    def __init__(self, cameras: Sequence[str] = ("agentview",), image_size: int = 64, max_steps: int = 80,
                 exec_steps: int = 8, past_offset: int = 4, blind: bool = False, random_start: bool = True,
                 floor: bool = True, cull: bool = True, shift: Mapping[str, Any] | None = None,
                 distractors: int = 0) -> None:
        unknown = set(cameras) - set(DEMO_CAMERAS)
        if unknown or not cameras:
            raise ValueError(f"demo views {list(cameras)}: expected a non-empty subset of {list(DEMO_CAMERAS)}")
        self.spec = EnvSpec(cameras=tuple(cameras), image_size=image_size, model_size=image_size, state_dim=8,
                            action_dim=7, max_steps=max_steps, exec_steps=exec_steps, past_offset=past_offset,
                            binarize_gripper=True, gripper_index=-1, fps=20)
        self.blind, self.random_start = blind, random_start
        self.floor_z = TABLE_TOP_Z + FLOOR_M if floor else None
        from vjepa_wam.sim.demo_shift import DemoShifter, SceneEditor, distractor_count

        self.shift = Shift.from_dict(shift) if shift is not None else None
        self._env = _make_scene(self.spec.fps, distractor_count(self.shift, distractors))
        self.cull = cull
        geomgroup = np.asarray(self.sim._render_context_offscreen.vopt.geomgroup, dtype=bool)
        self._drawn_groups, self._hidden_group = geomgroup, int(np.flatnonzero(~geomgroup)[0])
        self._arm_look = self._arm_looks()
        self.draw_arm()
        self.target = TARGETS[0]
        self.instruction = INSTRUCTIONS[self.target]
        self.spoiled = False  # the gripper reached elsewhere before reaching the target's zone
        self._last: Observation | None = None
        edited = self.shift is not None or distractors
        self.editor = SceneEditor(self, {c: self._cube(c) for c in TARGETS}, TABLE_TOP_Z) if edited else None
        self._shifter = DemoShifter(self.editor, self.shift) if self.editor is not None else None
        self._frame = 0  # env steps since reset (the noise shift draws each frame's noise from it)

    def _arm_looks(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The arm's and pedestal's geoms (indices) with their drawing groups and colours for each ``ARM_MESHES``
        value: ``"visual"`` as robosuite builds them, ``"collision"`` with the visual geoms hidden and the collision
        geoms moved into a drawn group, coloured like the visual ones."""
        import mujoco

        model = self.sim.model._model
        bodies = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in model.geom_bodyid]
        drawn = self._drawn_groups[np.clip(model.geom_group, 0, len(self._drawn_groups) - 1)]
        arm = np.array([b.startswith(ARM_BODIES) for b in bodies])
        visual = np.flatnonzero(arm & drawn)
        collision = np.flatnonzero(arm & ((model.geom_contype | model.geom_conaffinity) > 0) & ~drawn)
        index = np.concatenate([visual, collision])
        groups, rgba = model.geom_group[index].copy(), model.geom_rgba[index].copy()
        swapped_groups, swapped_rgba = groups.copy(), rgba.copy()
        swapped_groups[: len(visual)] = self._hidden_group
        swapped_groups[len(visual):] = int(np.flatnonzero(self._drawn_groups)[0])
        swapped_rgba[len(visual):] = ARM_RGBA
        return {"visual": (index, groups, rgba), "collision": (index, swapped_groups, swapped_rgba)}

    def draw_arm(self, meshes: str = ARM_MESHES) -> None:
        """Draws the arm and its pedestal with their ``"collision"`` meshes (the task's frames, ``ARM_MESHES``) or
        their ``"visual"`` ones (robosuite's look: ``make bench-render`` compares the two)."""
        index, groups, rgba = self._arm_look[meshes]
        model = self.sim.model._model
        model.geom_group[index], model.geom_rgba[index] = groups, rgba

    # -- privileged state (expert, success) ------------------------------------------------------------
    @property
    def sim(self) -> Any:
        return self._env.sim

    def _cube(self, colour: str) -> Any:
        return self._env.cubeA if colour == "red" else self._env.cubeB

    def cube_position(self, colour: str) -> np.ndarray:
        return self.sim.data.body_xpos[self.sim.model.body_name2id(self._cube(colour).root_body)].copy()

    def eef_position(self) -> np.ndarray:
        return np.asarray(self._env._eef_xpos, dtype=np.float64).copy()

    def _place_cubes(self, rng: np.random.Generator) -> None:
        for colour in TARGETS:
            cells = CELLS[colour]
            cube, yaw = self._cube(colour), rng.uniform(0.0, 2 * np.pi)
            xy = np.asarray(cells[rng.integers(len(cells))]) + rng.uniform(-JITTER_M, JITTER_M, size=2)
            pose = [*xy, TABLE_TOP_Z + float(cube.size[2]), np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            self.sim.data.set_joint_qpos(cube.joints[0], np.asarray(pose))
            self.sim.data.set_joint_qvel(cube.joints[0], np.zeros(6))
        self.sim.forward()

    def touching(self, colour: str) -> bool:
        return bool(self._env.check_contact(self._env.robots[0].gripper, self._cube(colour)))

    def _tip_offset(self, colour: str) -> tuple[float, float]:
        """The gripper tip's horizontal distance from a cube's centre and its height above the cube's top face."""
        cube, tip = self.cube_position(colour), self.eef_position()
        top = cube[2] + float(self._cube(colour).size[2])
        return float(np.linalg.norm(tip[:2] - cube[:2])), float(tip[2] - top)

    def in_zone(self, colour: str) -> bool:
        distance, height = self._tip_offset(colour)
        return distance <= ZONE_RADIUS_M and height <= ZONE_HEIGHT_M

    def reached_elsewhere(self) -> bool:
        """The tip is below the target zone's ceiling but outside the zone (a reach at the wrong place)."""
        distance, height = self._tip_offset(self.target)
        return height <= ZONE_HEIGHT_M and distance > ZONE_RADIUS_M

    def gripper_contact(self) -> bool:
        """The gripper touches the table or a cube."""
        gripper = self._env.robots[0].gripper
        return bool(self._env.check_contact(gripper, "table_collision") or self.touching("red")
                    or self.touching("green"))

    def expert_action(self) -> np.ndarray:
        """Scripted expert (reads privileged state): move towards the target and descend as it gets closer (a
        cone: the start height from ``DESCENT_RADIUS_M`` away, just above the top within 1 cm), so demonstrations
        only ever go low near the target and actions vary smoothly with the state."""
        cube, eef = self.cube_position(self.target), self.eef_position()
        top = cube[2] + float(self._cube(self.target).size[2])
        distance = float(np.linalg.norm(cube[:2] - eef[:2]))
        height = np.clip((distance - 0.01) / DESCENT_RADIUS_M, 0.0, 1.0) * (self._travel_z - top - HOVER_M)
        goal = np.array([cube[0], cube[1], top + HOVER_M + height])
        action = np.zeros(7)
        action[:3] = np.clip((goal - eef) * GAIN, -1.0, 1.0)
        action[6] = 1.0
        return action

    # -- what the policy sees ---------------------------------------------------------------------------
    def robot_state(self) -> dict[str, np.ndarray]:
        """Proprioception at the current simulator state (also what demonstrations store)."""
        robot = self._env.robots[0]
        qpos = self.sim.data.qpos
        return {"eef_pos": self.eef_position(), "eef_axis_angle": quat_xyzw_to_axis_angle(self._env._eef_xquat),
                "gripper_qpos": qpos[robot._ref_gripper_joint_pos_indexes].copy(),
                "joint_pos": qpos[robot._ref_joint_pos_indexes].copy()}

    def render(self, view: str) -> np.ndarray:
        side = self.spec.image_size
        if self.blind:
            return np.zeros((side, side, 3), dtype=np.uint8)
        camera = DEMO_CAMERAS[view]
        hidden = self._outside_view(self.sim.model.camera_name2id(camera)) if self.cull else np.zeros(0, int)
        groups = self.sim.model._model.geom_group
        shown = groups[hidden].copy()
        groups[hidden] = self._hidden_group
        try:
            image = self.sim.render(camera_name=camera, width=side, height=side)
        finally:
            groups[hidden] = shown
        image = np.ascontiguousarray(image[::-1])
        if self._shifter is not None:
            image = self._shifter.frame(image, self._frame, list(DEMO_CAMERAS).index(view))
        return image

    def _outside_view(self, camera_id: int) -> np.ndarray:
        """Drawn geoms whose bounding spheres lie wholly outside the camera's view frustum.

        llvmpipe processes every drawn mesh, in view or not, and most of the Panda's arm is above the 64 px front
        view most of the time (skipping it saves about 12% of a frame here: ``make bench-render``).  A geom whose
        bounding sphere (``geom_rbound`` about ``geom_xpos``, the pose ``mjv_updateScene`` draws) is wholly outside
        one of the frustum's side planes, or wholly behind the camera, adds no pixel: with reflections off and no
        shadow cast in this scene, the frame is identical without it (checked in tests).
        """
        model, data = self.sim.model._model, self.sim.data._data
        rot = data.cam_xmat[camera_id].reshape(3, 3)
        p = (data.geom_xpos - data.cam_xpos[camera_id]) @ rot  # camera frame: x right, y up, looking along -z
        half = np.radians(model.cam_fovy[camera_id]) / 2  # square images: the same half-angle across
        cos, sin, depth, radius = np.cos(half), np.sin(half), -p[:, 2], model.geom_rbound
        outside = ((np.abs(p[:, 0]) * cos - depth * sin > radius) | (np.abs(p[:, 1]) * cos - depth * sin > radius)
                   | (depth < -radius))
        drawn = self._drawn_groups[np.clip(model.geom_group, 0, len(self._drawn_groups) - 1)]
        return np.flatnonzero(outside & drawn & (radius > 0))

    def observation(self) -> Observation:
        state = self.robot_state()
        return Observation({c: self.render(c) for c in self.spec.cameras},
                           np.concatenate([state["eef_pos"], state["eef_axis_angle"], state["gripper_qpos"]])
                           .astype(np.float32), self.instruction)

    def reset(self, seed: int | None = None, init_state: int | None = None, render: bool = True) -> Observation | None:
        seed = 0 if seed is None else int(seed)
        np.random.seed(seed)  # robosuite's initial joint noise draws from numpy's global generator
        self._env.reset()
        self._place_cubes(np.random.default_rng(seed // len(TARGETS)))  # seeds 2k, 2k + 1: one scene, both targets
        import mujoco

        context = self.sim._render_context_offscreen
        context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.target = TARGETS[seed % len(TARGETS)]
        self.instruction = INSTRUCTIONS[self.target]
        self.spoiled, self._last, self._frame = False, None, 0
        start_offset = None
        if self._shifter is not None:
            start_offset = self._shifter.on_reset(seed)
            self.instruction = self._shifter.instruction(self.target, TARGETS) or self.instruction
        self._travel_z = float(self.eef_position()[2])
        if start_offset is not None:
            self._travel_z += float(start_offset[2])
        if self.random_start:
            self._place_at_start(np.random.default_rng((seed, 1)), start_offset)
        return self.observation() if render else None

    def _place_at_start(self, rng: np.random.Generator, offset: np.ndarray | None = None) -> None:
        """Places the gripper (unrendered) at a random point at the start height, so that neither the start state
        nor the direction the gripper has been moving tells where the target is: only vision does (``offset``: the
        robot_init shift's move of that point).

        The arm's joints are solved for it by damped least squares from robosuite's (noised) home pose, keeping the
        home orientation; the arm is at rest and the gripper closed, as the expert holds it.  Driving there with
        the controller instead took 20 control steps, about a fifth of an episode's simulation.
        """
        import mujoco

        goal = np.array([rng.uniform(*START_X), rng.uniform(*START_Y), self._travel_z])
        if offset is not None:
            goal[:2] += offset[:2]
        robot = self._env.robots[0]
        model, data = self.sim.model._model, self.sim.data._data
        joints, dofs, site = (np.asarray(robot._ref_joint_pos_indexes), np.asarray(robot._ref_joint_vel_indexes),
                              robot.eef_site_id)
        home_R = data.site_xmat[site].reshape(3, 3).copy()
        jac_pos, jac_rot = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        quat, rot_err = np.zeros(4), np.zeros(3)
        for _ in range(IK_ITERATIONS):
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mju_mat2Quat(quat, (home_R @ data.site_xmat[site].reshape(3, 3).T).flatten())
            mujoco.mju_quat2Vel(rot_err, quat, 1.0)
            err = np.concatenate([goal - data.site_xpos[site], rot_err])
            if np.abs(err).max() < IK_TOLERANCE:
                break
            mujoco.mj_jacSite(model, data, jac_pos, jac_rot, site)
            jac = np.vstack([jac_pos[:, dofs], jac_rot[:, dofs]])
            data.qpos[joints] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-8 * np.eye(6), err)
        else:
            raise RuntimeError(f"demo start {goal.tolist()}: inverse kinematics left an error of "
                               f"{np.abs(err).max():.2e}")
        data.qpos[robot._ref_gripper_joint_pos_indexes] = CLOSED_FINGERS
        data.qvel[dofs] = 0.0
        data.qvel[robot._ref_gripper_joint_vel_indexes] = 0.0
        robot.gripper.current_action = np.array([-1.0, 1.0])  # the closing command's ramp, fully applied
        self.sim.forward()

    def step(self, action: np.ndarray, render: bool = True) -> tuple[Observation | None, bool]:
        if self.spoiled:  # the episode has failed: keep the last frame, skip the physics
            self._last = self._last or self.observation()
            return (self._last if render else None), False
        action = np.asarray(action, dtype=np.float64).copy()
        if self.floor_z is not None:  # workspace floor: the controller never drives the tip below it
            action[2] = max(action[2], (self.floor_z - self.eef_position()[2]) * GAIN)
        self._env.step(action)
        self._frame += 1
        success = self.in_zone(self.target)
        self.spoiled = not success and (self.gripper_contact() or self.reached_elsewhere())
        return (self.observation() if render else None), success

    def close(self) -> None:
        self._env.close()

    def noisy_expert_walk(self, seed: int, noise: float, steps: int | None = None) -> Iterator[int]:
        """Resets to ``seed`` (unrendered) and steps the expert with Gaussian noise of std ``noise`` on its
        translation, yielding the step index before each action, until success, a failed reach or ``steps``
        (default the step limit): states where the arm swings into and out of view, for render checks."""
        self.reset(seed=seed, render=False)
        rng = np.random.default_rng((seed, 29))
        for step in range(self.spec.max_steps if steps is None else steps):
            yield step
            action = self.expert_action()
            action[:3] = np.clip(action[:3] + rng.normal(0.0, noise, 3), -1.0, 1.0)
            _, success = self.step(action, render=False)
            if success or self.spoiled:
                return

    @classmethod
    def episodes(cls, tasks: Sequence[str] | None = None, episodes_per_task: int | None = None,
                 first_seed: int = EVAL_SEED_OFFSET, categories: Sequence[str] | str | None = None,
                 levels: Sequence[int] = LEVELS, shift_seed: int = 0, **options: Any) -> list[EpisodeSpec]:
        """``episodes_per_task`` (default 10) episodes per target colour, seeds from ``first_seed``.

        With ``categories`` (``"all"``: ``vjepa_wam.sim.shift.CATEGORIES``, the ``demo_shift`` suite): the unshifted
        episodes, ``episodes_per_task`` (default 4) per target and level, then the same scenes under each category's
        shift, one block of them per level (``vjepa_wam.sim.shift.shift_episodes``; ``shift_seed`` seeds the draws).
        """
        if options:
            raise ValueError(f"unknown demo listing options {sorted(options)}")
        if first_seed % len(TARGETS):
            raise ValueError(f"first_seed={first_seed} must be a multiple of {len(TARGETS)} "
                             "(seed % 2 picks the target)")
        default = 10 if categories is None else 4
        per_task = default if episodes_per_task is None else episodes_per_task
        count = per_task * (1 if categories is None else len(levels))
        episodes = []
        for index in select_tasks(TARGETS, tasks, "demo"):
            colour = TARGETS[index]
            seeds = [first_seed + len(TARGETS) * i + index for i in range(count)]
            episodes += [EpisodeSpec(f"demo/{colour}/{s}", "demo", colour, seed=s) for s in seeds]
        if categories is None:
            return episodes
        return shift_episodes(episodes, CATEGORIES if categories == "all" else list(categories), levels, shift_seed)
