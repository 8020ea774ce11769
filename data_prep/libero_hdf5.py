"""Original LIBERO HDF5 demonstrations -> episode shards (``vjepa-wam-prep libero-hdf5``).

Layout (REFERENCE "Real data layouts"): ``data/demo_i/obs/{agentview_rgb, eye_in_hand_rgb, ee_states,
gripper_states, joint_states}``, ``data/demo_i/actions``; the instruction is ``language_instruction`` in
the JSON attribute ``problem_info`` of the group ``data``.  State is 8-d: end-effector position (3) and
axis-angle (3) from ``ee_states`` (6-d in LIBERO) and the two gripper joint positions ``gripper_states``.
Actions are the 7-d delta end-effector commands.  Views are renamed ``agentview_rgb`` -> ``agentview``
and ``eye_in_hand_rgb`` -> ``wrist`` (other keys lose their ``_rgb`` suffix), the names the configs use.  The original files hold images upside down (OpenGL convention); they are
rotated by 180 degrees on conversion, which is exactly what the LIBERO rollout adapter does to its renders, so
training and rollouts see the same orientation.  Files whose ``data`` attribute ``image_orientation`` is
``as_observed`` (the demo writer's) are stored unchanged.  Control runs at 20 Hz.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_prep.shards import EpisodeError, FileHashes, validate_episode
from vjepa_wam.data.shards import Episode, check_view_name, sanitize_key

DEFAULT_VIEWS = ("agentview_rgb", "eye_in_hand_rgb")
VIEW_NAMES = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "wrist"}  # shard view names (model configs use these)
STATE_KEYS = ("ee_states", "gripper_states")  # 6 + 2 = 8
ORIENTATION = (
    "as the policy observes it: original LIBERO HDF5 frames (upside down, OpenGL convention) rotated by 180 degrees, "
    "as the LIBERO rollout adapter rotates its renders; files marked image_orientation=as_observed unchanged"
)


@dataclass(frozen=True)
class DemoRef:
    file: Path
    demo: str
    key: str  # '<file relative to the source root>/<demo>'


def _demo_index(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


class LiberoHDF5Source:
    """Every ``data/demo_*`` of every ``*.hdf5`` under ``src`` (or the single file ``src``), sorted.

    Args:
        src: a LIBERO HDF5 file or a directory searched recursively.
        views: observation image keys, in model order.
        fps: control rate in Hz (LIBERO: 20).
    """

    name = "libero-hdf5"

    def __init__(self, src: str | Path, views: tuple[str, ...] = DEFAULT_VIEWS, fps: float = 20.0) -> None:
        self.src = Path(src)
        if not self.src.exists():
            raise FileNotFoundError(f"LIBERO source {self.src} does not exist")
        self.root = self.src.parent if self.src.is_file() else self.src
        self.views, self.fps = tuple(views), fps
        self.view_names = {v: check_view_name(VIEW_NAMES.get(v, v.removesuffix("_rgb"))) for v in self.views}
        self.hashes = FileHashes(self.root)

    def files(self) -> list[Path]:
        files = [self.src] if self.src.is_file() else sorted(self.src.rglob("*.hdf5"))
        if not files:
            raise FileNotFoundError(f"no *.hdf5 files under {self.src}")
        return files

    def refs(self) -> list[DemoRef]:
        import h5py

        refs = []
        for path in self.files():
            with h5py.File(path, "r") as f:
                if "data" not in f:
                    raise EpisodeError(path, "-", "data", "no 'data' group: not a LIBERO demo file")
                demos = sorted(f["data"].keys(), key=lambda n: (_demo_index(n), n))
            rel = path.relative_to(self.root).as_posix() if path.is_relative_to(self.root) else path.name
            refs += [DemoRef(path, d, f"{rel}/{d}") for d in demos]
        return refs

    @staticmethod
    def _instruction(f, path: Path, demo: str) -> str:
        raw = f["data"].attrs.get("problem_info")
        if raw is None:
            raise EpisodeError(
                path, demo, "data.attrs['problem_info']", "missing: expected a JSON attribute with language_instruction"
            )
        info = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
        if "language_instruction" not in info:
            raise EpisodeError(path, demo, "data.attrs['problem_info']['language_instruction']", "missing")
        return " ".join(str(info["language_instruction"]).split())

    @staticmethod
    def _read(group, path: Path, demo: str, key: str) -> np.ndarray:
        if key not in group:
            prefix = "obs/" if group.name.endswith("/obs") else ""
            raise EpisodeError(path, demo, prefix + key, f"missing (present: {sorted(group.keys())})")
        return group[key][()]

    def load(self, ref: DemoRef) -> Episode:
        import h5py

        path, demo = ref.file, ref.demo
        with h5py.File(path, "r") as f:
            instruction = self._instruction(f, path, demo)
            group = f["data"][demo]
            obs = group.get("obs")
            if obs is None:
                raise EpisodeError(path, demo, "obs", "missing observation group")
            ee = self._read(obs, path, demo, "ee_states")
            if ee.ndim != 2 or ee.shape[-1] < 6:
                raise EpisodeError(
                    path, demo, "obs/ee_states", f"shape {ee.shape}: expected (T, 6) position + axis-angle"
                )
            grip = self._read(obs, path, demo, "gripper_states")
            if grip.ndim != 2 or grip.shape[0] != ee.shape[0]:
                raise EpisodeError(path, demo, "obs/gripper_states", f"shape {grip.shape}: expected ({ee.shape[0]}, 2)")
            state = np.concatenate([ee[:, :6], grip], axis=1)
            actions = self._read(group, path, demo, "actions")
            frames = {self.view_names[v]: self._read(obs, path, demo, v) for v in self.views}
            if f["data"].attrs.get("image_orientation") != "as_observed":  # original LIBERO: upside down
                frames = {k: np.ascontiguousarray(v[:, ::-1, ::-1]) for k, v in frames.items()}
        rel, digest = self.hashes(path)
        stem = rel.removesuffix(".hdf5")
        ep = Episode(
            episode_id=sanitize_key(f"{stem}__{demo}"),
            frames=frames,
            actions=actions,
            state=state,
            instructions=[instruction],
            fps=self.fps,
            source={"files": {rel: digest}, "demo": demo},
        )
        keys = {"actions": f"data/{demo}/actions", "state": f"data/{demo}/obs/ee_states+gripper_states"}
        keys |= {self.view_names[v]: f"data/{demo}/obs/{v}" for v in self.views}
        return validate_episode(ep, path, state_dim=8, action_dim=7, keys=keys)

    def describe(self) -> dict:
        return {
            "layout": "libero-hdf5",
            "views": {self.view_names[v]: f"data/demo_i/obs/{v}" for v in self.views},
            "state": "obs/ee_states[:, :6] (position 3 + axis-angle 3) + obs/gripper_states (2)",
            "actions": "actions (7: delta end-effector 6 + gripper 1)",
            "image_orientation": ORIENTATION,
            "fps": self.fps,
        }
