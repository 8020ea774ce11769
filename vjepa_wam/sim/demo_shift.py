"""The demo task's distribution shifts: a :class:`~vjepa_wam.sim.shift.Shift` applied to its MuJoCo scene.

:class:`DemoShifter` is built by :class:`~vjepa_wam.sim.demo.DemoEnv` when its ``shift`` option is set; an unshifted
environment never builds one, so its episodes are exactly those of the plain task (checked in tests).  On every
reset the shifter re-draws the episode's perturbation from the shift and the episode seed (``shift.Shift.rng``) and
overwrites every scene field its category touches, so an environment reused across episodes carries nothing from
one episode into the next:

* ``camera``: ``cam_pos`` / ``cam_quat`` of the front camera (the wrist camera rides on the gripper: unchanged);
* ``robot_init``: the arm's joint positions after robosuite's reset, and an offset of the start point;
* ``language``: the instruction;
* ``light``: the scene's directional light (``light_dir``, ``light_diffuse``, ``light_specular``) and the headlight;
* ``texture``: the table material's colour (level 1), the table texture (2), the floor and wall textures too (3),
  uploaded to the GL context;
* ``noise``: every rendered frame, after rendering;
* ``layout``: the cubes' positions, and distractor boxes that only a layout-shifted scene contains.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import numpy as np

from vjepa_wam.sim import shift as shifts

if TYPE_CHECKING:
    from vjepa_wam.sim.demo import DemoEnv

DISTRACTOR_COLOURS = ((0.15, 0.35, 0.9), (0.95, 0.8, 0.15), (0.6, 0.25, 0.8))  # blue, yellow, purple
DISTRACTOR_HALF_M = 0.022
DISTRACTOR_AREA = ((-0.08, -0.24), (0.20, 0.24))  # table region seen by the front camera (x, y relative to centre)
DISTRACTOR_CLEARANCE_M = 0.09  # centre distance from either cube and from each other
TABLE_MATERIAL, BACKGROUND_MATERIALS = "table_ceramic", ("floorplane", "walls_mat")


@functools.cache
def distractor_scene() -> type:
    """robosuite's ``Stack`` with extra free boxes (``distractor0``, ...); registered with robosuite by name."""
    from robosuite.environments.manipulation.stack import Stack
    from robosuite.models.objects import BoxObject

    class DemoStackDistractors(Stack):
        def __init__(self, distractors: int = 1, **kwargs: Any) -> None:
            self.distractor_count = distractors
            super().__init__(**kwargs)

        def _load_model(self) -> None:
            super()._load_model()
            self.distractors = [BoxObject(name=f"distractor{i}", size=[DISTRACTOR_HALF_M] * 3, rgba=[*colour, 1.0])
                                for i, colour in enumerate(DISTRACTOR_COLOURS[: self.distractor_count])]
            self.model.merge_objects(self.distractors)

    return DemoStackDistractors


def distractor_count(shift: shifts.Shift | None) -> int:
    """Distractor boxes the scene of ``shift`` needs (0 unless it is a layout shift)."""
    return shifts.DISTRACTORS[shift.level - 1] if shift is not None and shift.category == "layout" else 0


class DemoShifter:
    """Applies one shift to one :class:`~vjepa_wam.sim.demo.DemoEnv` (see the module docstring)."""

    def __init__(self, env: DemoEnv, shift: shifts.Shift) -> None:
        import mujoco

        self.env, self.shift = env, shift
        model = env.sim.model._model
        self.camera = model.camera("agentview").id
        self.camera_pos, self.camera_quat = model.cam_pos[self.camera].copy(), model.cam_quat[self.camera].copy()
        self.light = {"dir": model.light_dir[0].copy(), "diffuse": model.light_diffuse[0].copy(),
                      "specular": model.light_specular[0].copy(), "head_diffuse": model.vis.headlight.diffuse.copy(),
                      "head_ambient": model.vis.headlight.ambient.copy()}
        self.materials = {name: model.material(name).id for name in (TABLE_MATERIAL, *BACKGROUND_MATERIALS)}
        self.mat_rgba = model.mat_rgba.copy()
        self._mujoco = mujoco
        self.seed = 0

    # -- per episode -------------------------------------------------------------------------------------------
    def on_reset(self, seed: int) -> np.ndarray:
        """Applies the scene part of the shift for episode ``seed``; returns the start-point offset (3,)."""
        self.seed = seed
        scene = {"camera": self._camera, "light": self._light, "texture": self._texture, "layout": self._layout,
                 "robot_init": self._robot}.get(self.shift.category)
        start = scene() if scene is not None else None
        self.env.sim.forward()
        return np.zeros(3) if start is None else start

    def instruction(self, target: str, others: tuple[str, ...]) -> str | None:
        """The episode's paraphrased instruction (None: not a language shift)."""
        if self.shift.category != "language":
            return None
        return shifts.paraphrase(self.shift, self.seed, target, next(c for c in others if c != target))

    def frame(self, image_HWC: np.ndarray, frame: int, view: int) -> np.ndarray:
        """A rendered frame as the shifted sensor returns it."""
        if self.shift.category != "noise":
            return image_HWC
        return shifts.sensor_noise(image_HWC, self.shift, self.seed, frame, view)

    # -- categories ----------------------------------------------------------------------------------------------
    def _camera(self) -> None:
        model, mujoco = self.env.sim.model._model, self._mujoco
        offset, rotation = shifts.camera_draw(self.shift, self.seed)
        frame = np.zeros(9)
        mujoco.mju_quat2Mat(frame, self.camera_quat)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (frame.reshape(3, 3) @ rotation).flatten())  # turned about an axis in its own frame
        model.cam_pos[self.camera] = self.camera_pos + offset
        model.cam_quat[self.camera] = quat

    def _light(self) -> None:
        model, base = self.env.sim.model._model, self.light
        gain, direction, tint = shifts.light_draw(self.shift, self.seed, base["dir"])
        model.light_dir[0] = direction
        model.light_diffuse[0] = np.clip(base["diffuse"] * gain * tint, 0, 1)
        model.light_specular[0] = np.clip(base["specular"] * gain, 0, 1)
        model.vis.headlight.diffuse = np.clip(base["head_diffuse"] * gain * tint, 0, 1)
        model.vis.headlight.ambient = np.clip(base["head_ambient"] * gain * tint, 0, 1)

    def _texture(self) -> None:
        model = self.env.sim.model._model
        rng = self.shift.rng(self.seed)
        model.mat_rgba[:] = self.mat_rgba
        if self.shift.level == 1:
            model.mat_rgba[self.materials[TABLE_MATERIAL], :3] = shifts.random_colour(rng)
            return
        repainted = (TABLE_MATERIAL,) + (BACKGROUND_MATERIALS if self.shift.level == 3 else ())
        for name in repainted:
            self._paint(int(model.mat_texid[self.materials[name], 1]), rng)  # texture role 1: mjTEXROLE_RGB

    def _paint(self, texture: int, rng: np.random.Generator) -> None:
        model = self.env.sim.model._model
        height, width, channels = (int(model.tex_height[texture]), int(model.tex_width[texture]),
                                   int(model.tex_nchannel[texture]))
        start = int(model.tex_adr[texture])
        image = shifts.pattern(rng, height, width)[..., :channels]
        model.tex_data[start:start + height * width * channels] = image.reshape(-1)
        context = self.env.sim._render_context_offscreen
        context.gl_ctx.make_current()
        self._mujoco.mjr_uploadTexture(model, context.con, texture)

    def _layout(self) -> None:
        env = self.env
        from vjepa_wam.sim.demo import TABLE_TOP_Z, TARGETS

        cubes = [env._cube(colour) for colour in TARGETS]
        offsets = shifts.layout_draw(self.shift, self.seed, len(cubes))
        placed = []
        for cube, offset in zip(cubes, offsets):
            qpos = env.sim.data.get_joint_qpos(cube.joints[0]).copy()
            qpos[:2] += offset
            env.sim.data.set_joint_qpos(cube.joints[0], qpos)
            placed.append(qpos[:2])
        low, high = DISTRACTOR_AREA
        boxes = env._env.distractors
        positions = shifts.distractor_positions(self.shift, self.seed, np.stack(placed), low, high,
                                                DISTRACTOR_CLEARANCE_M)
        yaws = self.shift.rng(self.seed, 2).uniform(0, 2 * np.pi, size=len(boxes))
        for box, xy, yaw in zip(boxes, positions, yaws):
            pose = [*xy, TABLE_TOP_Z + DISTRACTOR_HALF_M, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            env.sim.data.set_joint_qpos(box.joints[0], np.asarray(pose))
            env.sim.data.set_joint_qvel(box.joints[0], np.zeros(6))

    def _robot(self) -> np.ndarray:
        env = self.env
        robot = env._env.robots[0]
        joints, start = shifts.robot_draw(self.shift, self.seed, len(robot._ref_joint_pos_indexes))
        env.sim.data.qpos[robot._ref_joint_pos_indexes] += joints
        return start
