"""LeRobot datasets (format v2.0/v2.1 and v3.0) -> episode shards (``vjepa-wam-prep lerobot``).

Read directly with pyarrow and PyAV (H.264 and AV1), never through the ``lerobot`` package.

* v2.x: ``meta/info.json``, ``meta/episodes.jsonl`` (episode_index, tasks, length), ``meta/tasks.jsonl``,
  ``data/chunk-XXX/episode_XXXXXX.parquet`` and ``videos/chunk-XXX/<key>/episode_XXXXXX.mp4`` (paths
  from the ``data_path`` / ``video_path`` templates of info.json, chunk = episode // chunks_size).
* v3.0: ``meta/tasks.parquet`` (tasks as the pandas index, ``task_index``),
  ``meta/episodes/chunk-XXX/file-XXX.parquet`` (one row per episode: length, tasks,
  ``data/{chunk,file}_index``, ``videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}``),
  data and video files that hold many episodes each.

Presets fill in the keys of known datasets (docs/reference.md "Real data layouts"): ``libero`` (the LeRobot
LIBERO ports, 20 Hz), ``droid`` (``droid_1.0.1``, 15 Hz, three cameras, three instructions) and ``gr1``
(RoboCasa-GR1 GR00T data, ``meta/modality.json`` slicing the 44-d state/action to the 29-d
arm/hand/waist subset).  The rate in ``meta/info.json`` is checked against the preset's and against the
parquet timestamps; ``fps`` overrides a wrong declaration (the LeRobot LIBERO ports declare 10 fps for LIBERO's
20 Hz control, and write timestamps at the declared rate), and the manifest records that it did.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from data_prep.shards import EpisodeError, FileHashes, measured_fps, validate_episode
from vjepa_wam.core.io import read_json
from vjepa_wam.data.shards import Episode, check_view_name, sanitize_key

IMAGE_PREFIX = "observation.images."


@dataclass(frozen=True)
class LeRobotPreset:
    """Keys and checks of one family of LeRobot datasets.

    Args:
        image_keys: per view, the candidate feature keys (the first present is used).
        state_key / action_key: parquet columns.
        fps: expected frame rate (None: trust info.json, still checked against the timestamps).
        state_dim / action_dim: expected widths after slicing (None: not checked).
        instruction_columns: per-frame string columns holding the instructions (DROID); empty: the
            episode's tasks (or ``task_column`` mapped through the task table).
        task_column: per-frame task-index column used for the instruction (GR00T annotations).
        modality_groups: ``meta/modality.json`` groups kept, in this order, for state and action.
        view_names: shard view names per image key (default: the key without ``observation.images.``).
        orientation: how images are oriented, recorded in the manifest.
    """

    image_keys: tuple[tuple[str, ...], ...] = ()
    state_key: str = "observation.state"
    action_key: str = "action"
    fps: float | None = None
    state_dim: int | None = None
    action_dim: int | None = None
    instruction_columns: tuple[str, ...] = ()
    task_column: str | None = None
    modality_groups: tuple[str, ...] = ()
    view_names: tuple[str, ...] = ()
    orientation: str = "as stored in the source videos"


PRESETS: dict[str, LeRobotPreset] = {
    "libero": LeRobotPreset(
        image_keys=(("observation.images.image",), ("observation.images.wrist_image", "observation.images.image2")),
        fps=20.0,
        state_dim=8,
        action_dim=7,
        view_names=("agentview", "wrist"),
        orientation="as stored in the LeRobot LIBERO port (its frames were re-rendered upright, i.e. rotated "
        "180 degrees relative to the original LIBERO HDF5 images)",
    ),
    "droid": LeRobotPreset(
        image_keys=(
            ("observation.images.exterior_1_left",),
            ("observation.images.exterior_2_left",),
            ("observation.images.wrist_left",),
        ),
        fps=15.0,
        state_dim=8,
        instruction_columns=("language_instruction", "language_instruction_2", "language_instruction_3"),
    ),
    "gr1": LeRobotPreset(
        image_keys=(("observation.images.ego_view",),),
        fps=20.0,
        state_dim=29,
        action_dim=29,
        task_column="annotation.human.action.task_description",
        modality_groups=("left_arm", "right_arm", "left_hand", "right_hand", "waist"),
    ),
}


@dataclass(frozen=True)
class EpisodeInfo:
    index: int
    length: int
    tasks: tuple[str, ...]
    row: dict = field(default_factory=dict, compare=False, hash=False)  # v3.0 metadata row

    @property
    def key(self) -> str:
        return f"episode_{self.index:06d}"


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: expected a LeRobot v2.x metadata file")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _tasks_from_parquet(path: Path) -> dict[int, str]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    candidates = ["task", *[c for c in meta.get("index_columns", []) if isinstance(c, str)], "__index_level_0__"]
    column = next((c for c in candidates if c in table.column_names), None)
    if column is None or "task_index" not in table.column_names:
        raise ValueError(
            f"{path}: expected a 'task_index' column and the task strings (column 'task' or the pandas index)"
        )
    return dict(zip(table["task_index"].to_pylist(), table[column].to_pylist()))


class _V2Layout:
    """One parquet and one MP4 per (episode, camera)."""

    def __init__(self, root: Path, info: dict) -> None:
        self.root, self.info = root, info
        self.chunks = int(info.get("chunks_size", 1000))
        self.tasks = {t["task_index"]: t["task"] for t in _read_jsonl(root / "meta" / "tasks.jsonl")}

    def episodes(self) -> list[EpisodeInfo]:
        rows = _read_jsonl(self.root / "meta" / "episodes.jsonl")
        eps = [EpisodeInfo(int(r["episode_index"]), int(r["length"]), tuple(r.get("tasks", []))) for r in rows]
        return sorted(eps, key=lambda e: e.index)

    def data_file(self, ep: EpisodeInfo) -> Path:
        return self.root / self.info["data_path"].format(episode_chunk=ep.index // self.chunks, episode_index=ep.index)

    def table(self, ep: EpisodeInfo):
        import pyarrow.parquet as pq

        path = self.data_file(ep)
        if not path.is_file():
            raise EpisodeError(path, ep.index, None, "data file missing")
        return pq.read_table(path)

    def video(self, ep: EpisodeInfo, key: str) -> tuple[Path, float, float | None]:
        rel = self.info["video_path"].format(
            episode_chunk=ep.index // self.chunks, video_key=key, episode_index=ep.index
        )
        return self.root / rel, 0.0, None


class _V3Layout:
    """Many episodes per data / video file, located through the episodes metadata."""

    def __init__(self, root: Path, info: dict) -> None:
        self.root, self.info = root, info
        self.tasks = _tasks_from_parquet(root / "meta" / "tasks.parquet")
        self._cached: tuple[Path, object] | None = None

    def episodes(self) -> list[EpisodeInfo]:
        import pyarrow.parquet as pq

        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"{self.root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet episode metadata")
        eps = []
        for path in files:
            for row in pq.read_table(path).to_pylist():
                row = {k: v for k, v in row.items() if not k.startswith("stats/")}
                eps.append(
                    EpisodeInfo(int(row["episode_index"]), int(row["length"]), tuple(row.get("tasks") or []), row)
                )
        return sorted(eps, key=lambda e: e.index)

    def data_file(self, ep: EpisodeInfo) -> Path:
        rel = self.info["data_path"].format(
            chunk_index=ep.row["data/chunk_index"], file_index=ep.row["data/file_index"]
        )
        return self.root / rel

    def table(self, ep: EpisodeInfo):
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        path = self.data_file(ep)
        if not path.is_file():
            raise EpisodeError(path, ep.index, None, "data file missing")
        if self._cached is None or self._cached[0] != path:
            self._cached = (path, pq.read_table(path))
        table = self._cached[1]
        return table.filter(pc.equal(table["episode_index"], ep.index))

    def video(self, ep: EpisodeInfo, key: str) -> tuple[Path, float, float | None]:
        prefix = f"videos/{key}/"
        rel = self.info["video_path"].format(
            video_key=key, chunk_index=ep.row[prefix + "chunk_index"], file_index=ep.row[prefix + "file_index"]
        )
        return self.root / rel, float(ep.row[prefix + "from_timestamp"]), float(ep.row[prefix + "to_timestamp"])


LAYOUTS = {"v2.0": _V2Layout, "v2.1": _V2Layout, "v3.0": _V3Layout}


def decode_video(path: Path, start: float, stop: float | None, fps: float, episode: int, key: str) -> np.ndarray:
    """RGB frames (T, H, W, 3) of ``path`` with timestamps in [start, stop) (half-frame tolerance)."""
    import av

    if not path.is_file():
        raise EpisodeError(path, episode, key, "video file missing")
    half = 0.5 / fps
    frames = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if start > 0:
                container.seek(int(max(0.0, start - half) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                ts = float(frame.pts * stream.time_base)
                if ts < start - half:
                    continue
                if stop is not None and ts >= stop - half:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
    except av.error.FFmpegError as exc:
        raise EpisodeError(path, episode, key, f"cannot decode video: {exc}") from exc
    if not frames:
        raise EpisodeError(path, episode, key, f"no frames in [{start:.3f}, {stop}) s")
    return np.stack(frames)


def _decode_images(column: list, path: Path, episode: int, key: str) -> np.ndarray:
    """Frames stored in parquet as image structs {bytes, path} (PNG/JPEG)."""
    from PIL import Image

    try:
        return np.stack([np.asarray(Image.open(io.BytesIO(item["bytes"])).convert("RGB")) for item in column])
    except (OSError, TypeError, KeyError) as exc:
        raise EpisodeError(path, episode, key, f"cannot decode embedded images: {exc}") from exc


class LeRobotSource:
    """Episodes of a local LeRobot dataset.

    Args:
        src: dataset root (holding ``meta/info.json``).
        preset: keys and checks of a known dataset family (see :data:`PRESETS`), or None.
        image_keys: override the preset's camera features (model order); default: every video feature.
        view_names: override the shard view names (one per image key).
        state_key / action_key: override the preset's columns.
        fps_rtol: tolerated relative difference between declared and measured fps.
        fps: the data's true rate in Hz, overriding ``meta/info.json`` (recorded in the manifest); None: trust it.
    """

    name = "lerobot"

    def __init__(
        self,
        src: str | Path,
        preset: str | None = None,
        image_keys: list[str] | None = None,
        state_key: str | None = None,
        action_key: str | None = None,
        view_names: list[str] | None = None,
        fps_rtol: float = 0.05,
        fps: float | None = None,
    ) -> None:
        self.root = Path(src)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise FileNotFoundError(f"{info_path} not found: expected a LeRobot dataset root")
        self.info = read_json(info_path)
        version = self.info.get("codebase_version")
        if version not in LAYOUTS:
            raise ValueError(
                f"{info_path}: codebase_version {version!r} not supported; expected one of {sorted(LAYOUTS)}"
            )
        if preset is not None and preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
        self.preset_name, self.version = preset, version
        base = PRESETS[preset] if preset else LeRobotPreset()
        self.preset = replace(base, state_key=state_key or base.state_key, action_key=action_key or base.action_key)
        self.layout = LAYOUTS[version](self.root, self.info)
        self.features = self.info["features"]
        self.image_keys = self._resolve_image_keys(image_keys, info_path)
        names = (
            view_names
            or (self.preset.view_names if not image_keys else ())
            or [sanitize_key(k.removeprefix(IMAGE_PREFIX)) for k in self.image_keys]
        )
        if len(names) != len(self.image_keys):
            raise ValueError(
                f"{len(names)} view names {list(names)} for {len(self.image_keys)} image keys {self.image_keys}"
            )
        self.views = [check_view_name(n) for n in names]
        self.fps_rtol = fps_rtol
        self.declared_fps, self.fps = self._rates(fps, info_path)
        self.slices = self._modality_slices()
        self.hashes = FileHashes(self.root)

    def _rates(self, fps: float | None, info_path: Path) -> tuple[float, float]:
        """(rate declared in info.json, rate the episodes are recorded at) after checking them against the preset."""
        declared = float(self.info["fps"])
        rate = declared if fps is None else float(fps)
        expected = self.preset.fps
        if expected is not None and abs(rate - expected) > self.fps_rtol * expected:
            said = f"--fps says {rate:g}" if fps is not None else f"it declares fps {declared:g}"
            raise ValueError(
                f"{info_path}: {said}, but the {self.preset_name} preset expects {expected:g} fps. If the data runs at "
                f"{expected:g} Hz (LeRobot ports of LIBERO declare 10 for 20 Hz data), pass --fps {expected:g}: the "
                "manifest records the override"
            )
        return declared, rate

    def _check_timestamps(self, table, path: Path, ep: EpisodeInfo) -> None:
        """The parquet timestamps must run at the declared rate (written from it) or at the ``--fps`` override."""
        measured = measured_fps(np.asarray(table["timestamp"].to_pylist()))
        rates = sorted({self.declared_fps, self.fps})
        if any(abs(measured - r) <= self.fps_rtol * r for r in rates):
            return
        said = f"declares fps {self.declared_fps:g}" + (f" and --fps says {self.fps:g}" if len(rates) > 1 else "")
        raise EpisodeError(
            path, ep.index, "timestamp",
            f"the timestamps measure {measured:.3g} fps but meta/info.json {said}: pass --fps with the data's rate",
        )

    def _resolve_image_keys(self, image_keys: list[str] | None, info_path: Path) -> list[str]:
        if image_keys:
            missing = [k for k in image_keys if k not in self.features]
            if missing:
                raise ValueError(f"{info_path}: image keys {missing} not among the features {sorted(self.features)}")
            return list(image_keys)
        if not self.preset.image_keys:
            return [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        keys = []
        for candidates in self.preset.image_keys:
            found = next((k for k in candidates if k in self.features), None)
            if found is None:
                raise ValueError(f"{info_path}: none of {list(candidates)} among the features {sorted(self.features)}")
            keys.append(found)
        return keys

    def _modality_slices(self) -> dict[str, list[tuple[str, int, int]]]:
        if not self.preset.modality_groups:
            return {}
        path = self.root / "meta" / "modality.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: the {self.preset_name} preset slices state/action with it")
        modality = read_json(path)
        out = {}
        for part, default_key in (("state", self.preset.state_key), ("action", self.preset.action_key)):
            groups = modality.get(part, {})
            missing = [g for g in self.preset.modality_groups if g not in groups]
            if missing:
                raise ValueError(f"{path}: {part} groups {missing} missing (present: {sorted(groups)})")
            out[part] = [
                (groups[g].get("original_key", default_key), int(groups[g]["start"]), int(groups[g]["end"]))
                for g in self.preset.modality_groups
            ]
        return out

    def refs(self) -> list[EpisodeInfo]:
        return self.layout.episodes()

    def _column(self, table, key: str, path: Path, ep: int) -> np.ndarray:
        if key not in table.column_names:
            raise EpisodeError(path, ep, key, f"missing column (present: {sorted(table.column_names)})")
        values = table[key].to_pylist()
        try:
            return np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        except (TypeError, ValueError) as exc:
            raise EpisodeError(path, ep, key, f"not a numeric vector column: {exc}") from exc

    def _vector(self, table, part: str, key: str, path: Path, ep: int) -> np.ndarray:
        if part not in self.slices:
            return self._column(table, key, path, ep)
        return np.concatenate([self._column(table, k, path, ep)[:, a:b] for k, a, b in self.slices[part]], axis=1)

    def _instructions(self, table, ep: EpisodeInfo, path: Path) -> list[str]:
        if self.preset.instruction_columns:
            missing = [c for c in self.preset.instruction_columns if c not in table.column_names]
            if missing:
                raise EpisodeError(path, ep.index, missing[0], "missing instruction column")
            texts = [table[c][0].as_py() if table.num_rows else "" for c in self.preset.instruction_columns]
        elif self.preset.task_column and self.preset.task_column in table.column_names:
            texts = [
                self.layout.tasks.get(int(i), "") for i in dict.fromkeys(table[self.preset.task_column].to_pylist())
            ]
        elif ep.tasks:
            texts = list(ep.tasks)
        else:
            texts = [self.layout.tasks.get(int(i), "") for i in dict.fromkeys(table["task_index"].to_pylist())]
        return list(dict.fromkeys(" ".join(str(t).split()) for t in texts if t and str(t).strip()))

    def _frames(self, table, ep: EpisodeInfo, key: str, path: Path) -> np.ndarray:
        if self.features[key].get("dtype") == "image":
            return _decode_images(table[key].to_pylist(), path, ep.index, key)
        video, start, stop = self.layout.video(ep, key)
        self.hashes(video)
        # frames are matched to [start, stop) within half a frame: the denser of the two rates keeps that exact
        return decode_video(video, start, stop, max(self.fps, self.declared_fps), ep.index, key)

    def load(self, ep: EpisodeInfo) -> Episode:
        path = self.layout.data_file(ep)
        table = self.layout.table(ep)
        if table.num_rows == 0:
            raise EpisodeError(path, ep.index, None, "empty episode (0 rows)")
        if table.num_rows != ep.length:
            raise EpisodeError(
                path, ep.index, "length", f"{table.num_rows} rows but the episode metadata says {ep.length}"
            )
        if "timestamp" in table.column_names and table.num_rows > 1:
            self._check_timestamps(table, path, ep)
        frames = {}
        for view, key in zip(self.views, self.image_keys):
            frames[view] = self._frames(table, ep, key, path)
            if frames[view].shape[0] != ep.length:
                video = self.layout.video(ep, key)[0]
                raise EpisodeError(
                    video, ep.index, key, f"{frames[view].shape[0]} video frames for {ep.length} data rows"
                )
        episode = Episode(
            episode_id=sanitize_key(f"{self.root.name}__episode_{ep.index:06d}"),
            frames=frames,
            actions=self._vector(table, "action", self.preset.action_key, path, ep.index),
            state=self._vector(table, "state", self.preset.state_key, path, ep.index),
            instructions=self._instructions(table, ep, path),
            fps=self.fps,
            source={"episode_index": ep.index},
        )
        rel, digest = self.hashes(path)
        files = {rel: digest} | {
            self.hashes(self.layout.video(ep, k)[0])[0]: self.hashes(self.layout.video(ep, k)[0])[1]
            for k in self.image_keys
            if self.features[k].get("dtype") == "video"
        }
        episode.source["files"] = dict(sorted(files.items()))
        keys = {"actions": self.preset.action_key, "state": self.preset.state_key, "instruction": "tasks"}
        keys |= dict(zip(self.views, self.image_keys))
        return validate_episode(episode, path, self.preset.state_dim, self.preset.action_dim, keys)

    def describe(self) -> dict:
        return {
            "layout": f"lerobot-{self.version}",
            "preset": self.preset_name,
            "views": dict(zip(self.views, self.image_keys)),
            "state": self.slices.get("state") or self.preset.state_key,
            "actions": self.slices.get("action") or self.preset.action_key,
            "image_orientation": self.preset.orientation,
            "fps": self.fps,
            "declared_fps": self.declared_fps,
            "fps_overridden": self.fps != self.declared_fps,
        }
