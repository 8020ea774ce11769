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

:class:`SceneEditor` holds the edits themselves (from the scene as built), for the shifter and for the pretraining
corpus's randomized scenes.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from vjepa_wam.sim import shift as shifts

DISTRACTOR_COLOURS = ((0.15, 0.35, 0.9), (0.95, 0.8, 0.15), (0.6, 0.25, 0.8))  # blue, yellow, purple
DISTRACTOR_HALF_M = 0.022
DISTRACTOR_AREA = ((-0.08, -0.24), (0.20, 0.24))  # table region seen by the front camera (x, y relative to centre)
DISTRACTOR_CLEARANCE_M = 0.09  # centre distance from either cube and from each other
HIDDEN_Y_M = 2.5  # unused distractors rest on the floor this far to the side: outside every view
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


def distractor_count(shift: shifts.Shift | None, requested: int = 0) -> int:
    """Distractor boxes of a scene: those of a layout shift, else ``requested`` (the pretraining corpus's)."""
    if shift is not None and shift.category == "layout":
        if requested:
            raise ValueError(f"DemoEnv: distractors={requested} with a layout shift, which brings its own")
        return shifts.DISTRACTORS[shift.level - 1]
    return requested


class SceneEditor:
    """Edits of one :class:`~vjepa_wam.sim.demo.DemoEnv`'s scene, each from the scene as built (nothing accumulates):
    the front camera's pose, the light, material colours and textures, the poses and colours of boxes.

    Used by :class:`DemoShifter` and by the pretraining corpus (``experiments.video_corpus``).

    Args:
        env: the :class:`~vjepa_wam.sim.demo.DemoEnv`.
        cubes: the task's cubes by colour (robosuite ``BoxObject``s).
        table_top_z: height of the table's top face.
    """

    def __init__(self, env: Any, cubes: dict[str, Any], table_top_z: float) -> None:
        import mujoco

        self.env, self.cubes, self.table_top_z, self._mujoco = env, cubes, table_top_z, mujoco
        model = self.model
        self.camera = model.camera("agentview").id
        self.camera_pos, self.camera_quat = model.cam_pos[self.camera].copy(), model.cam_quat[self.camera].copy()
        self.light = {"dir": model.light_dir[0].copy(), "diffuse": model.light_diffuse[0].copy(),
                      "specular": model.light_specular[0].copy(), "head_diffuse": model.vis.headlight.diffuse.copy(),
                      "head_ambient": model.vis.headlight.ambient.copy()}
        self.materials = {name: model.material(name).id for name in (TABLE_MATERIAL, *BACKGROUND_MATERIALS)}
        self.mat_rgba = model.mat_rgba.copy()
        self.distractors = list(getattr(env._env, "distractors", []))
        self._painted: dict[int, np.ndarray] = {}  # texture id -> its texels as built

    @property
    def model(self) -> Any:
        return self.env.sim.model._model

    def set_camera(self, offset: np.ndarray, rotation: np.ndarray) -> None:
        """The front camera moved by ``offset`` (3,) and turned by ``rotation`` (3, 3) about axes of its own frame."""
        frame, quat = np.zeros(9), np.zeros(4)
        self._mujoco.mju_quat2Mat(frame, self.camera_quat)
        self._mujoco.mju_mat2Quat(quat, (frame.reshape(3, 3) @ rotation).flatten())
        self.model.cam_pos[self.camera] = self.camera_pos + offset
        self.model.cam_quat[self.camera] = quat

    def set_light(self, gain: float, direction: np.ndarray, tint: np.ndarray) -> None:
        """The directional light and the headlight scaled by ``gain`` and tinted; the light along ``direction``."""
        model, base = self.model, self.light
        model.light_dir[0] = direction
        model.light_diffuse[0] = np.clip(base["diffuse"] * gain * tint, 0, 1)
        model.light_specular[0] = np.clip(base["specular"] * gain, 0, 1)
        model.vis.headlight.diffuse = np.clip(base["head_diffuse"] * gain * tint, 0, 1)
        model.vis.headlight.ambient = np.clip(base["head_ambient"] * gain * tint, 0, 1)

    def tint(self, material: str, rgb: np.ndarray | None) -> None:
        """A material's colour (multiplies its texture); None: colour and texture as built."""
        index = self.materials[material]
        self.model.mat_rgba[index] = self.mat_rgba[index]
        if rgb is not None:
            self.model.mat_rgba[index, :3] = rgb
        texture = self._texture(material)
        if texture in self._painted:
            self._upload(texture, self._painted.pop(texture))

    def paint(self, material: str, rng: np.random.Generator) -> None:
        """A random pattern (``shift.pattern``) as the material's texture, uploaded to the GL context."""
        model, texture = self.model, self._texture(material)
        height, width, channels = (int(model.tex_height[texture]), int(model.tex_width[texture]),
                                   int(model.tex_nchannel[texture]))
        if texture not in self._painted:
            self._painted[texture] = model.tex_data[self._texels(texture)].copy()
        self._upload(texture, shifts.pattern(rng, height, width)[..., :channels].reshape(-1))

    def _texture(self, material: str) -> int:
        return int(self.model.mat_texid[self.materials[material], 1])  # texture role 1: mjTEXROLE_RGB

    def _texels(self, texture: int) -> slice:
        model = self.model
        start = int(model.tex_adr[texture])
        return slice(start, start + int(model.tex_height[texture] * model.tex_width[texture]
                                        * model.tex_nchannel[texture]))

    def _upload(self, texture: int, texels: np.ndarray) -> None:
        self.model.tex_data[self._texels(texture)] = texels
        context = self.env.sim._render_context_offscreen
        context.gl_ctx.make_current()
        self._mujoco.mjr_uploadTexture(self.model, context.con, texture)

    def place(self, box: Any, xy: np.ndarray, yaw: float, z: float) -> None:
        """A free box at rest at ``(x, y, z)`` turned by ``yaw`` about the vertical."""
        data = self.env.sim.data
        data.set_joint_qpos(box.joints[0], np.asarray([*xy, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
        data.set_joint_qvel(box.joints[0], np.zeros(6))

    def colour(self, box: Any, rgb: np.ndarray) -> None:
        """A box's colour (its visual geoms; they have no texture)."""
        for name in box.visual_geoms:
            self.model.geom_rgba[self.model.geom(name).id, :3] = rgb

    def hide_distractors(self) -> None:
        """Every distractor box at rest on the floor, far outside any view."""
        for i, box in enumerate(self.distractors):
            self.place(box, np.array([0.3 + 0.2 * i, HIDDEN_Y_M]), 0.0, DISTRACTOR_HALF_M)


class DemoShifter:
    """Applies one shift to one :class:`~vjepa_wam.sim.demo.DemoEnv` (see the module docstring)."""

    def __init__(self, editor: SceneEditor, shift: shifts.Shift | None) -> None:
        self.editor, self.env, self.shift = editor, editor.env, shift
        self.seed = 0

    # -- per episode -------------------------------------------------------------------------------------------
    def on_reset(self, seed: int) -> np.ndarray:
        """Hides the distractors, applies the scene part of the shift for episode ``seed``; returns the start-point
        offset (3,)."""
        self.seed = seed
        self.editor.hide_distractors()
        category = self.shift.category if self.shift is not None else None
        scene = {"camera": self._camera, "light": self._light, "texture": self._texture, "layout": self._layout,
                 "robot_init": self._robot}.get(category)
        start = scene() if scene is not None else None
        self.env.sim.forward()
        return np.zeros(3) if start is None else start

    def instruction(self, target: str, others: tuple[str, ...]) -> str | None:
        """The episode's paraphrased instruction (None: not a language shift)."""
        if self.shift is None or self.shift.category != "language":
            return None
        return shifts.paraphrase(self.shift, self.seed, target, next(c for c in others if c != target))

    def frame(self, image_HWC: np.ndarray, frame: int, view: int) -> np.ndarray:
        """A rendered frame as the shifted sensor returns it."""
        if self.shift is None or self.shift.category != "noise":
            return image_HWC
        return shifts.sensor_noise(image_HWC, self.shift, self.seed, frame, view)

    # -- categories ----------------------------------------------------------------------------------------------
    def _camera(self) -> None:
        self.editor.set_camera(*shifts.camera_draw(self.shift, self.seed))

    def _light(self) -> None:
        self.editor.set_light(*shifts.light_draw(self.shift, self.seed, self.editor.light["dir"]))

    def _texture(self) -> None:
        rng = self.shift.rng(self.seed)
        for name in (TABLE_MATERIAL, *BACKGROUND_MATERIALS):
            self.editor.tint(name, None)
        if self.shift.level == 1:
            self.editor.tint(TABLE_MATERIAL, shifts.random_colour(rng))
            return
        for name in (TABLE_MATERIAL,) + (BACKGROUND_MATERIALS if self.shift.level == 3 else ()):
            self.editor.paint(name, rng)

    def _layout(self) -> None:
        env, cubes = self.env, list(self.editor.cubes.values())
        offsets = shifts.layout_draw(self.shift, self.seed, len(cubes))
        placed = []
        for cube, offset in zip(cubes, offsets):
            qpos = env.sim.data.get_joint_qpos(cube.joints[0]).copy()
            qpos[:2] += offset
            env.sim.data.set_joint_qpos(cube.joints[0], qpos)
            placed.append(qpos[:2])
        low, high = DISTRACTOR_AREA
        positions = shifts.distractor_positions(self.shift, self.seed, np.stack(placed), low, high,
                                                DISTRACTOR_CLEARANCE_M)
        yaws = self.shift.rng(self.seed, 2).uniform(0, 2 * np.pi, size=len(positions))
        for box, xy, yaw in zip(self.editor.distractors, positions, yaws):
            self.editor.place(box, xy, yaw, self.editor.table_top_z + DISTRACTOR_HALF_M)

    def _robot(self) -> np.ndarray:
        robot = self.env._env.robots[0]
        joints, start = shifts.robot_draw(self.shift, self.seed, len(robot._ref_joint_pos_indexes))
        self.env.sim.data.qpos[robot._ref_joint_pos_indexes] += joints
        return start
