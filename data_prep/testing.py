"""Tiny synthetic datasets in the exact real on-disk layouts (tests, docs, benchmarks, ``configs/tiny``).

* :func:`write_libero_hdf5`: a LIBERO demo file (``data/demo_i/obs/...``, ``actions``, ``states``, the
  ``problem_info`` JSON attribute on ``data``).
* :func:`write_lerobot_dataset`: a LeRobot dataset in format v2.1 (one parquet + one MP4 per episode,
  ``meta/*.jsonl``) or v3.0 (many episodes per parquet / MP4 file, ``meta/tasks.parquet`` and
  ``meta/episodes/chunk-XXX/file-XXX.parquet`` with from/to timestamps), MP4s written by PyAV in
  H.264 or AV1, optionally with DROID's three instruction columns or GR00T's ``meta/modality.json``.
* :func:`prepare_tiny_libero`: a tiny LIBERO-layout dataset run through the project's own converters.
* :class:`TinySyntheticDataModule`: the real :class:`~vjepa_wam.data.datamodules.WAMDataModule` over a tiny dataset
  that writes itself on first use (``prepare_data`` runs original-layout LIBERO HDF5 -> shards -> stats when
  ``root`` holds no manifest, then the prompt embeddings of the configured text encoder and, in cached-latent
  mode, the latent cache cut with the datamodule's own sample geometry), so the tiny configs (``configs/tiny/``)
  train from a fresh clone in any order with nothing downloaded.  It lives with the converter tools it runs:
  ``vjepa_wam`` imports nothing of ``data_prep``.
* :func:`flip_bit`, :func:`write_foreign_tar`, :func:`relist_shard`: the damage that shard checks must catch
  (bit rot, a foreign tar listed as a shard), for tests and ``docs/integrity_cases.py``.

Frames are smooth gradients with a moving square, so that consecutive frames differ and tiny encoders
produce non-trivial latents.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from data_prep.latents import write_latents
from data_prep.text import write_text_cache
from vjepa_wam.data import latent_cache as lc
from vjepa_wam.data.datamodules import WAMDataModule
from vjepa_wam.core.io import atomic_path, save_torch_atomic, write_bytes_atomic, write_text_atomic, write_video
from vjepa_wam.core.settings import POSITIVE_INT, check_settings

# codec -> (PyAV encoder, pixel format, encoder options)
VIDEO_CODECS = {
    "h264": ("libx264", "yuv420p", {"crf": "10", "g": "8"}),
    "av1": ("libsvtav1", "yuv420p", {"crf": "20", "svtav1-params": "log-level=1"}),
}
GR1_MODALITY = {  # GR00T GR1 44-d layout; the 29-d arm/hand/waist subset is what the gr1 preset keeps
    "state": {
        "left_arm": {"start": 0, "end": 7},
        "left_hand": {"start": 7, "end": 13},
        "left_leg": {"start": 13, "end": 19},
        "neck": {"start": 19, "end": 22},
        "right_arm": {"start": 22, "end": 29},
        "right_hand": {"start": 29, "end": 35},
        "right_leg": {"start": 35, "end": 41},
        "waist": {"start": 41, "end": 44},
    },
    "video": {"ego_view": {"original_key": "observation.images.ego_view"}},
    "annotation": {"human.action.task_description": {}, "human.validity": {}},
}
GR1_MODALITY["action"] = GR1_MODALITY["state"]


def synthetic_frames(t_count: int, size: int | tuple[int, int], seed: int, view: int = 0) -> np.ndarray:
    """uint8 (T, H, W, 3): a colour gradient (per seed/view) with a square moving over time."""
    h, w = (size, size) if isinstance(size, int) else size
    rng = np.random.default_rng([seed, view])
    base = rng.uniform(40, 200, size=3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = base[None, None] + 40 * np.stack([xx / w, yy / h, (xx + yy) / (h + w)], -1)
    frames = np.repeat(img[None], t_count, 0)
    side = max(2, min(h, w) // 4)
    for t in range(t_count):
        y0 = int((t * 3 + seed * 7) % max(1, h - side))
        x0 = int((t * 2 + view * 5) % max(1, w - side))
        frames[t, y0 : y0 + side, x0 : x0 + side] = 255 - base
    return frames.clip(0, 255).astype(np.uint8)


def _trajectory(rng: np.random.Generator, t_count: int, dim: int) -> np.ndarray:
    return np.cumsum(rng.normal(0, 0.05, size=(t_count, dim)), 0)


# -- LIBERO HDF5 ------------------------------------------------------------------------------------------
def write_libero_hdf5(
    path: str | Path,
    n_demos: int = 2,
    T: int = 40,
    image_size: int = 32,
    instruction: str = "put the black bowl on the plate",
    seed: int = 0,
    alignment: str = "observation_before_action",
    bddl_file: str | None = None,
    regenerated: bool = False,
) -> Path:
    """Write a LIBERO demo file (images upside down as in LIBERO; float64 low-dim, as LIBERO).

    ``data/demo_i/states`` holds the MuJoCo state before each action ([time, qpos, qvel]; qpos[0:7] the arm) and
    ``obs/joint_states`` the arm joints of the stored observation, so a reader can tell the frame alignment:
    ``observation_after_action`` as LIBERO's own files (``scripts/create_dataset.py`` records the observation
    returned by each ``env.step(action)``), ``observation_before_action`` as the regenerated sets.  ``regenerated``
    writes no ``data`` attributes at all (no ``problem_info``), as the 256 px no-op-filtered regeneration does.
    ``bddl_file`` names the task's BDDL file (default: the file's name less ``_demo.hdf5``, as LIBERO's).
    """
    import h5py

    if alignment not in ("observation_after_action", "observation_before_action"):
        raise ValueError(f"unknown alignment {alignment!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        if not regenerated:
            problem = {
                "problem_name": "libero_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": instruction,
            }
            data.attrs["problem_info"] = json.dumps(problem)
            env_args = {"type": 1, "env_name": "Libero_Tabletop_Manipulation", "env_kwargs": {}}
            data.attrs["env_args"] = json.dumps(env_args)
            task = path.stem.removesuffix("_demo")  # LIBERO names its files after the task's BDDL file
            data.attrs["bddl_file_name"] = bddl_file or f"libero/libero/bddl_files/{task}.bddl"
            data.attrs["macros_image_convention"] = "opengl"
            data.attrs["total"] = n_demos * T
        for i in range(n_demos):
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = T
            demo.attrs["init_state"] = rng.normal(size=10)
            obs = demo.create_group("obs")
            obs["agentview_rgb"] = synthetic_frames(T, image_size, seed * 1000 + i, 0)
            obs["eye_in_hand_rgb"] = synthetic_frames(T, image_size, seed * 1000 + i, 1)
            ee = _trajectory(rng, T, 6)
            obs["ee_pos"], obs["ee_ori"], obs["ee_states"] = ee[:, :3], ee[:, 3:], ee
            obs["gripper_states"] = np.abs(_trajectory(rng, T, 2)) * 0.04
            joints = _trajectory(rng, T + 1, 7)  # arm joints before action t: joints[t]; after it: joints[t + 1]
            after = alignment == "observation_after_action"
            obs["joint_states"] = joints[1:] if after else joints[:-1]
            demo["states"] = np.concatenate([0.05 * np.arange(T)[:, None], joints[:-1], rng.normal(size=(T, 12))], 1)
            demo["actions"] = np.concatenate([rng.uniform(-1, 1, (T, 6)), np.sign(rng.normal(size=(T, 1)))], 1)
            demo["rewards"] = np.zeros(T, dtype=np.uint8)
            demo["dones"] = np.eye(1, T, T - 1, dtype=np.uint8)[0]
            demo["robot_states"] = rng.normal(size=(T, 9))
    return path


# -- MP4 ------------------------------------------------------------------------------------------------
def _write_preset_video(path: Path, frames_THWC: np.ndarray, fps: float, codec: str) -> None:
    """An MP4 in one of :data:`VIDEO_CODECS`' presets (the parent directory created)."""
    if codec not in VIDEO_CODECS:
        raise ValueError(f"unknown video codec {codec!r}; expected one of {sorted(VIDEO_CODECS)}")
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration otherwise
    path.parent.mkdir(parents=True, exist_ok=True)
    write_video(path, frames_THWC, fps, *VIDEO_CODECS[codec])


# -- LeRobot ----------------------------------------------------------------------------------------------
@dataclass
class LeRobotSpec:
    """What a synthetic LeRobot dataset contains.

    Args:
        version: "v2.1" (also used for GR00T's v2.0-like data) or "v3.0".
        n_episodes: episodes.
        T: frames per episode (an int, or one per episode).
        image_size: square frame side (multiples of 16 keep every codec happy).
        fps: the true frame rate (timestamps are written at this rate).
        declared_fps: fps written in info.json (defaults to ``fps``; differ to simulate a wrong port).
        image_keys: video features.
        state_dim / action_dim: widths of ``observation.state`` / ``action``.
        instructions: one task per episode (cycled).
        droid_instructions: also write DROID's ``language_instruction{,_2,_3}`` columns.
        modality: write this as ``meta/modality.json`` (GR00T data).
        codec: "h264" or "av1".
        episodes_per_file: v3.0 only, episodes packed per data / video file.
        seed: random seed.
    """

    version: str = "v2.1"
    n_episodes: int = 2
    T: int | Sequence[int] = 24
    image_size: int = 32
    fps: float = 20.0
    declared_fps: float | None = None
    image_keys: tuple[str, ...] = ("observation.images.image", "observation.images.wrist_image")
    state_dim: int = 8
    action_dim: int = 7
    instructions: tuple[str, ...] = ("pick up the red cube", "open the top drawer")
    droid_instructions: bool = False
    modality: dict | None = None
    codec: str = "h264"
    episodes_per_file: int = 2
    seed: int = 0
    lengths: list[int] = field(init=False)

    def __post_init__(self) -> None:
        self.lengths = [self.T] * self.n_episodes if isinstance(self.T, int) else list(self.T)


def _features(spec: LeRobotSpec) -> dict:
    feats = {
        k: {
            "dtype": "video",
            "shape": [spec.image_size, spec.image_size, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.fps": spec.fps, "video.codec": spec.codec, "video.pix_fmt": "yuv420p", "has_audio": False},
        }
        for k in spec.image_keys
    }
    feats["observation.state"] = {"dtype": "float32", "shape": [spec.state_dim], "names": None}
    feats["action"] = {"dtype": "float32", "shape": [spec.action_dim], "names": None}
    for k, dt in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    if spec.droid_instructions:
        for k in ("language_instruction", "language_instruction_2", "language_instruction_3"):
            feats[k] = {"dtype": "string", "shape": [1], "names": None}
    return feats


def _episode_table(spec: LeRobotSpec, ep: int, start_index: int, task_index: int) -> dict:
    rng = np.random.default_rng([spec.seed, ep])
    t_count = spec.lengths[ep]
    cols = {
        "observation.state": _trajectory(rng, t_count, spec.state_dim).astype(np.float32),
        "action": rng.uniform(-1, 1, (t_count, spec.action_dim)).astype(np.float32),
        "timestamp": (np.arange(t_count) / spec.fps).astype(np.float32),
        "frame_index": np.arange(t_count),
        "episode_index": np.full(t_count, ep),
        "index": start_index + np.arange(t_count),
        "task_index": np.full(t_count, task_index),
    }
    if spec.modality is not None:
        cols["annotation.human.action.task_description"] = np.full(t_count, task_index)
    if spec.droid_instructions:
        base = spec.instructions[task_index]
        for k, text in (
            ("language_instruction", base),
            ("language_instruction_2", f"{base} please"),
            ("language_instruction_3", ""),
        ):
            cols[k] = np.array([text] * t_count, dtype=object)
    return cols


def _to_arrow(cols: dict):
    import pyarrow as pa

    arrays = {}
    for k, v in cols.items():
        if v.dtype == object:
            arrays[k] = pa.array(list(v), type=pa.string())
        elif v.ndim == 2:
            arrays[k] = pa.array(list(v), type=pa.list_(pa.from_numpy_dtype(v.dtype)))
        else:
            arrays[k] = pa.array(v)
    return pa.table(arrays)


def _write_parquet(table, path: Path) -> None:
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _concat_tables(tables: list[dict]) -> dict:
    return {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}


def _write_meta_common(root: Path, spec: LeRobotSpec, extra: dict) -> None:
    info = {
        "codebase_version": spec.version,
        "robot_type": "panda",
        "fps": spec.declared_fps or spec.fps,
        "total_episodes": spec.n_episodes,
        "total_frames": sum(spec.lengths),
        "total_tasks": len(spec.instructions),
        "chunks_size": 1000,
        "splits": {"train": f"0:{spec.n_episodes}"},
        "features": _features(spec),
        **extra,
    }
    (root / "meta").mkdir(parents=True, exist_ok=True)
    write_text_atomic(root / "meta" / "info.json", json.dumps(info, indent=4))
    if spec.modality is not None:
        write_text_atomic(root / "meta" / "modality.json", json.dumps(spec.modality, indent=4))


def _frames_for(spec: LeRobotSpec, ep: int) -> dict[str, np.ndarray]:
    return {
        k: synthetic_frames(spec.lengths[ep], spec.image_size, spec.seed * 1000 + ep, v)
        for v, k in enumerate(spec.image_keys)
    }


def _write_v21(root: Path, spec: LeRobotSpec) -> None:

    _write_meta_common(
        root,
        spec,
        {
            "total_chunks": 1,
            "total_videos": spec.n_episodes * len(spec.image_keys),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        },
    )
    tasks = [{"task_index": i, "task": t} for i, t in enumerate(spec.instructions)]
    write_text_atomic(root / "meta" / "tasks.jsonl", "".join(json.dumps(t) + "\n" for t in tasks))
    lines, start = [], 0
    for ep in range(spec.n_episodes):
        task = ep % len(spec.instructions)
        lines.append(
            json.dumps({"episode_index": ep, "tasks": [spec.instructions[task]], "length": spec.lengths[ep]}) + "\n"
        )
        cols = _episode_table(spec, ep, start, task)
        start += spec.lengths[ep]
        data_path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        data_path.parent.mkdir(parents=True, exist_ok=True)
        _write_parquet(_to_arrow(cols), data_path)
        for key, frames in _frames_for(spec, ep).items():
            _write_preset_video(root / f"videos/chunk-000/{key}/episode_{ep:06d}.mp4", frames, spec.fps, spec.codec)
    write_text_atomic(root / "meta" / "episodes.jsonl", "".join(lines))


def _write_v30_tasks(root: Path, spec: LeRobotSpec) -> None:
    import pyarrow as pa

    # pandas' layout for DataFrame({"task_index": ...}, index=tasks): the index is a stored column
    pandas_meta = {"index_columns": ["__index_level_0__"], "columns": []}
    tasks = pa.table(
        {
            "task_index": pa.array(range(len(spec.instructions)), pa.int64()),
            "__index_level_0__": pa.array(list(spec.instructions)),
        }
    )
    _write_parquet(
        tasks.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), root / "meta/tasks.parquet"
    )


def _write_v30_file(root: Path, spec: LeRobotSpec, file_index: int, start: int, rows: dict) -> int:
    """One data parquet + one MP4 per camera holding several episodes; appends their metadata rows."""

    first = file_index * spec.episodes_per_file
    tables, video_frames, t_offset = [], {k: [] for k in spec.image_keys}, 0
    for ep in range(first, min(first + spec.episodes_per_file, spec.n_episodes)):
        task, length = ep % len(spec.instructions), spec.lengths[ep]
        tables.append(_episode_table(spec, ep, start, task))
        row = {
            "episode_index": ep, "tasks": [spec.instructions[task]], "length": length,
            "data/chunk_index": 0, "data/file_index": file_index,
            "dataset_from_index": start, "dataset_to_index": start + length,
        }  # fmt: skip
        for key, frames in _frames_for(spec, ep).items():
            video_frames[key].append(frames)
            row |= {
                f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index,
                f"videos/{key}/from_timestamp": t_offset / spec.fps,
                f"videos/{key}/to_timestamp": (t_offset + length) / spec.fps,
            }  # fmt: skip
        t_offset, start = t_offset + length, start + length
        for k, v in row.items():
            rows.setdefault(k, []).append(v)
    data_path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
    data_path.parent.mkdir(parents=True, exist_ok=True)
    _write_parquet(_to_arrow(_concat_tables(tables)), data_path)
    for key, frames in video_frames.items():
        video = root / f"videos/{key}/chunk-000/file-{file_index:03d}.mp4"
        _write_preset_video(video, np.concatenate(frames), spec.fps, spec.codec)
    return start


def _write_v30(root: Path, spec: LeRobotSpec) -> None:
    import pyarrow as pa

    _write_meta_common(
        root,
        spec,
        {
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        },
    )
    _write_v30_tasks(root, spec)
    rows: dict = {}
    start = 0
    for file_index in range(-(-spec.n_episodes // spec.episodes_per_file)):
        start = _write_v30_file(root, spec, file_index, start, rows)
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    _write_parquet(pa.table(rows), ep_path)


def write_lerobot_dataset(root: str | Path, spec: LeRobotSpec | None = None) -> Path:
    """Write a LeRobot dataset (v2.1 or v3.0 layout, real MP4 files) under ``root``."""
    spec = spec or LeRobotSpec()
    writers = {"v2.0": _write_v21, "v2.1": _write_v21, "v3.0": _write_v30}
    if spec.version not in writers:
        raise ValueError(f"unknown LeRobot version {spec.version!r}; expected one of {sorted(writers)}")
    root = Path(root)
    writers[spec.version](root, spec)
    return root


def prepare_tiny_libero(
    out: str | Path,
    n_files: int = 2,
    n_demos: int = 2,
    T: int = 24,
    image_size: int = 32,
    encoder: str | None = "vjepa2_1_tiny",
    text_encoder: str = "tiny_text",
    shard_size: int = 1,
    stride: int = 4,
    chunk: int = 8,
) -> Path:
    """A ready-to-train tiny LIBERO dataset root: HDF5 sources -> shards -> stats -> text (-> latents).

    Returns the dataset root (``out/root``); ``encoder=None`` skips the latent cache (online mode only).
    """
    from data_prep.libero_hdf5 import LiberoHDF5Source
    from data_prep.shards import write_dataset
    from data_prep.stats import compute_stats
    from vjepa_wam.data.samples import SampleSpec

    out = Path(out)
    for i in range(n_files):
        write_libero_hdf5(out / "src" / f"task_{i}_demo.hdf5", n_demos, T, image_size, f"task number {i}", seed=i)
    root = out / "root"
    write_dataset(LiberoHDF5Source(out / "src"), root, shard_size=shard_size)
    compute_stats(root)
    write_text_cache(root, text_encoder, device="cpu")
    if encoder is not None:
        write_latents(root, encoder, device="cpu", spec=SampleSpec(chunk=chunk, decision_stride=stride))
    return root


def write_encoder_weights(path: str | Path, encoder: str = "vjepa2_1_tiny", seed: int = 0,
                          rename_key: bool = False) -> Path:
    """A V-JEPA-family encoder's weights in the official ``.pt`` layout (container key, ``module.backbone.``
    prefix), perturbed by ``seed``; ``rename_key`` renames one attention weight, as a mismatched file would."""
    import torch

    from vjepa_wam.encoders import build_encoder
    from vjepa_wam.encoders.vjepa import official_state_dict

    model = build_encoder(encoder)
    with torch.no_grad():
        gen = torch.Generator().manual_seed(seed)
        for p in model.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=gen))
    ((key, state),) = official_state_dict(model).items()
    if rename_key:
        name = next(k for k in state if k.endswith("qkv.weight"))
        state[name + "_renamed"] = state.pop(name)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_torch_atomic({key: state}, path)


# -- damaged shards -----------------------------------------------------------------------------------------
def write_model_config(path: str | Path, **wam: Any) -> Path:
    """A training-config fragment holding only ``model.init_args.wam`` (the fields given; the rest WAMConfig's), what
    ``vjepa-wam-prep latents --config`` reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, yaml.safe_dump({"model": {"init_args": {"wam": wam}}}))
    return path


def flip_bit(path: str | Path, fraction: float = 0.5) -> None:
    """Flips one bit at ``fraction`` of a file's length: same size, as bit rot does."""
    path = Path(path)
    data = bytearray(path.read_bytes())
    data[int(len(data) * fraction)] ^= 0x10
    write_bytes_atomic(path, bytes(data))


def write_foreign_tar(path: str | Path) -> None:
    """A tar of other files (a README and an image) where a shard should be."""
    from vjepa_wam.data.shards import write_tar_atomic

    write_tar_atomic(path, [("readme.txt", b"not a shard\n"), ("image.png", b"\x89PNG" + bytes(64))])


def relist_shard(root: str | Path, shard_path: str) -> None:
    """Rewrites the manifest's sha256 and size of one shard, so that a foreign tar is listed as if it were it."""
    from vjepa_wam.core.io import sha256_file

    root = Path(root)
    manifest = json.loads((root / "manifest.json").read_text())
    for shard in manifest["shards"]:
        if shard["path"] == shard_path:
            shard["sha256"], shard["bytes"] = sha256_file(root / shard_path), (root / shard_path).stat().st_size
    write_text_atomic(root / "manifest.json", json.dumps(manifest))


class TinySyntheticDataModule(WAMDataModule):
    """:class:`WAMDataModule` whose dataset is synthesized at ``root`` when missing.

    Args:
        n_files: LIBERO HDF5 files (one instruction each).
        n_demos: demonstrations per file.
        episode_length: frames per demonstration.
        source_image_size: side of the synthetic camera images.
        **kwargs: :class:`WAMDataModule` arguments (``root`` must end in ``/root``: sources go beside it).
    """

    SETTINGS = {"n_files": POSITIVE_INT, "n_demos": POSITIVE_INT, "episode_length": POSITIVE_INT,
                "source_image_size": POSITIVE_INT}

    def __init__(
        self, n_files: int = 2, n_demos: int = 2, episode_length: int = 24, source_image_size: int = 32, **kwargs
    ) -> None:
        check_settings("data.init_args", type(self), locals())
        super().__init__(**kwargs)
        if self.root.name != "root":
            raise ValueError(f"TinySyntheticDataModule root must end in '/root' (got {self.root})")
        self.synthetic = {"n_files": n_files, "n_demos": n_demos, "T": episode_length, "image_size": source_image_size}

    def prepare_data(self) -> None:
        if not (self.root / "manifest.json").is_file():
            prepare_tiny_libero(self.root.parent, encoder=None, text_encoder=self.text_encoder, **self.synthetic)
        if not (lc.text_dir(self.root, self.text_encoder) / "index.json").is_file():
            write_text_cache(self.root, self.text_encoder, device="cpu")
        if self.latents == "cached":
            key = self.expected_encoder_identity()["key"]
            if not (lc.latent_dir(self.root, self.encoder, key, self.precision) / "manifest.json").is_file():
                write_latents(
                    self.root, self.encoder, weights=self.encoder_weights, precision=self.precision, device="cpu",
                    spec=self.spec, views=self.views, image_size=self.image_size,
                )
