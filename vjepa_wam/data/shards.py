"""The on-disk format of episode and latent shards: deterministic tar members, frame codecs, readers.

Everything that writes or reads a shard goes through this module, so the format is defined once
(STYLE "The way data flows").  A shard is a plain POSIX tar (WebDataset layout): the members of one
record share a key and differ by suffix, ``<key>.<suffix>``.  Episode shards hold one record per
episode, ``meta.json`` first (so a reader can drop an episode without reading its frames), then
``actions.npy`` (T, A) float32, ``state.npy`` (T, S) float32 and one member per camera view.

Frame codec (per-view member ``<view>.npy`` by default): raw uint8 (T, H, W, 3) arrays.  Lossless, so
cached latents and online-mode clips are computed from exactly the same pixels; decoding is a memory
copy, so the online dataloader spends its CPU on clip slicing instead of video decoding; LeRobot
sources are MP4 already, and re-encoding would add a second lossy generation.  The cost is disk:
LIBERO at 128 px is about 16 MB per demonstration (27 GB for all 1,693).  For very large datasets
(DROID) the ``mp4`` codec (H.264, yuv444p, CRF 18, one keyframe per episode) trades a little fidelity
and decode time for several times less disk (how much depends on the footage).

Tar headers are fixed (mtime 0, uid/gid 0, empty user/group names, mode 0644, GNU format) and the
member order is fixed, so re-writing the same episodes gives byte-identical shards.

Shape letters as in ``vjepa_wam/constants.py``.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import tarfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vjepa_wam.io import atomic_path, write_video

EPISODE_FORMAT = "vjepa_wam.episodes/1"
META, ACTIONS, STATE = "meta.json", "actions.npy", "state.npy"
RESERVED_VIEW_NAMES = ("meta", "actions", "state")
_KEY_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_VIEW_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


class ShardError(ValueError):
    """A shard that cannot be read (corrupted, truncated, or inconsistent with its manifest)."""


# -- helpers ---------------------------------------------------------------------------------------
def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sanitize_key(text: str) -> str:
    """A WebDataset-safe record key: letters, digits, '_' and '-' only (no dots, no slashes)."""
    key = re.sub(r"[^A-Za-z0-9_\-]+", "_", text.replace("/", "__")).strip("_")
    if not key:
        raise ValueError(f"cannot build a record key from {text!r}")
    return key


def check_view_name(view: str) -> str:
    if not _VIEW_RE.match(view) or view in RESERVED_VIEW_NAMES:
        raise ValueError(
            f"view name {view!r} is not usable in a shard: expected letters, digits, '_' or '-', "
            f"and none of {RESERVED_VIEW_NAMES}"
        )
    return view


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def npy_load(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def json_bytes(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


# -- frame codecs -------------------------------------------------------------------------------------
class FrameCodec:
    """Encodes a view's frames (T, H, W, 3) uint8 into one tar member and back."""

    suffix: str = ""

    def encode(self, frames_THWC: np.ndarray) -> bytes:
        raise TypeError(f"{type(self).__name__} does not encode")

    def decode(self, data: bytes) -> np.ndarray:
        raise TypeError(f"{type(self).__name__} does not decode")


class NpyCodec(FrameCodec):
    """Raw uint8 arrays in .npy: lossless, decode = memcpy."""

    suffix = "npy"

    def encode(self, frames_THWC: np.ndarray) -> bytes:
        return npy_bytes(frames_THWC)

    def decode(self, data: bytes) -> np.ndarray:
        return npy_load(data)


class Mp4Codec(FrameCodec):
    """H.264 (libx264, yuv444p, CRF 18, all frames in one GOP) in an in-memory MP4; lossy, far smaller than npy."""

    suffix = "mp4"

    def __init__(self, crf: int = 18) -> None:
        self.crf = crf

    def encode(self, frames_THWC: np.ndarray) -> bytes:
        buf = io.BytesIO()
        # single thread + fixed options: the bitstream is a function of the pixels only
        options = {"crf": str(self.crf), "preset": "medium", "threads": "1", "g": str(max(len(frames_THWC), 1))}
        write_video(buf, frames_THWC, 20, "libx264", "yuv444p", options, threads=1)
        return buf.getvalue()

    def decode(self, data: bytes) -> np.ndarray:
        import av

        with av.open(io.BytesIO(data)) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        return np.stack(frames)


FRAME_CODECS: dict[str, Callable[[], FrameCodec]] = {"npy": NpyCodec, "mp4": Mp4Codec}


def frame_codec(name: str) -> FrameCodec:
    if name not in FRAME_CODECS:
        raise ValueError(f"unknown frame codec {name!r}; expected one of {sorted(FRAME_CODECS)}")
    return FRAME_CODECS[name]()


# -- episodes ---------------------------------------------------------------------------------------
@dataclass
class Episode:
    """One demonstration in memory.

    Args:
        episode_id: record key (letters, digits, '_' and '-').
        frames: view name -> uint8 (T, H, W, 3), views in model order.
        actions: (T, A) float32 (A may be 0 for action-free data).
        state: (T, S) float32.
        instructions: one or more task instructions (DROID has three).
        fps: control / frame rate in Hz.
        source: free-form provenance (source file relative to the source root, its sha256, ...).
    """

    episode_id: str
    frames: dict[str, np.ndarray]
    actions: np.ndarray
    state: np.ndarray
    instructions: list[str]
    fps: float
    source: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.state.shape[0])

    @property
    def views(self) -> list[str]:
        return list(self.frames)

    def meta(self, codec: str) -> dict:
        return {
            "episode_id": self.episode_id,
            "instructions": list(self.instructions),
            "fps": float(self.fps),
            "length": self.length,
            "views": self.views,
            "frame_codec": codec,
            "source": self.source,
        }


def encode_episode(episode: Episode, codec: str = "npy") -> list[tuple[str, bytes]]:
    """Tar members (name, bytes) of one episode, in the fixed order meta, actions, state, views."""
    if not _KEY_RE.match(episode.episode_id):
        raise ValueError(f"episode id {episode.episode_id!r} is not a valid record key (use sanitize_key)")
    enc = frame_codec(codec)
    key = episode.episode_id
    members = [
        (f"{key}.{META}", json_bytes(episode.meta(codec))),
        (f"{key}.{ACTIONS}", npy_bytes(episode.actions.astype(np.float32, copy=False))),
        (f"{key}.{STATE}", npy_bytes(episode.state.astype(np.float32, copy=False))),
    ]
    members += [(f"{key}.{check_view_name(v)}.{enc.suffix}", enc.encode(f)) for v, f in episode.frames.items()]
    return members


def decode_episode(key: str, parts: dict[str, bytes], views: list[str] | None = None) -> Episode:
    """Episode from its tar members (suffix -> bytes); ``views`` selects and orders the camera views."""
    meta = json.loads(parts[META])
    dec = frame_codec(meta["frame_codec"])
    wanted = meta["views"] if views is None else views
    missing = [v for v in wanted if f"{v}.{dec.suffix}" not in parts]
    if missing:
        raise ShardError(f"episode {key}: views {missing} missing (stored views: {meta['views']})")
    return Episode(
        episode_id=meta["episode_id"],
        frames={v: dec.decode(parts[f"{v}.{dec.suffix}"]) for v in wanted},
        actions=npy_load(parts[ACTIONS]),
        state=npy_load(parts[STATE]),
        instructions=list(meta["instructions"]),
        fps=float(meta["fps"]),
        source=meta.get("source", {}),
    )


# -- deterministic tar writing --------------------------------------------------------------------------
def add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    tar.addfile(info, io.BytesIO(data))


def write_tar_atomic(path: str | Path, members: Iterator[tuple[str, bytes]] | list[tuple[str, bytes]]) -> str:
    """Write members to ``path`` atomically (``vjepa_wam.io.atomic_path``); returns the shard's sha256."""
    with atomic_path(path) as tmp:
        with tarfile.open(tmp, "w", format=tarfile.GNU_FORMAT) as tar:
            for name, data in members:
                add_member(tar, name, data)
        digest = sha256_file(tmp)
    return digest


# -- reading ------------------------------------------------------------------------------------------
def split_member(name: str) -> tuple[str, str]:
    """'<dir>/<key>.<suffix...>' -> (key, suffix); the key is everything before the first dot of the basename."""
    base = name.rsplit("/", 1)[-1]
    key, _, suffix = base.partition(".")
    return key, suffix


def iter_records(
    path: str | Path,
    keep: Callable[[dict], bool] | None = None,
    expected: int | None = None,
    skip_corrupt: bool = False,
) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Records (key, {suffix: bytes}) of one shard, in order.

    Args:
        path: the shard.
        keep: called with a record's decoded ``meta.json`` (its first member); records it rejects
            are skipped without reading their other members.
        expected: number of records the manifest lists for this shard; fewer means truncation.
        skip_corrupt: warn and stop reading this shard instead of raising :class:`ShardError`.
    """
    path = str(path)
    count, key, parts, dropping = 0, None, {}, False
    try:
        with tarfile.open(path, "r:") as tar:
            for info in tar:
                k, suffix = split_member(info.name)
                if k != key:
                    if key is not None and not dropping:
                        yield key, parts
                    if key is not None:
                        count += 1
                    key, parts, dropping = k, {}, False
                if dropping or not info.isfile():
                    continue
                data = tar.extractfile(info).read()
                if len(data) != info.size:
                    raise tarfile.ReadError(f"member {info.name} has {len(data)} of {info.size} bytes")
                if suffix == META and keep is not None and not keep(json.loads(data)):
                    dropping = True
                    continue
                parts[suffix] = data
            if key is not None:
                count += 1
                if not dropping:
                    yield key, parts
    except (tarfile.TarError, EOFError, OSError, json.JSONDecodeError) as exc:
        msg = f"corrupted or truncated shard {path}: {type(exc).__name__}: {exc}"
        if not skip_corrupt:
            raise ShardError(msg) from exc
        warnings.warn(msg + " (skipped)", stacklevel=2)
        return
    if expected is not None and count != expected:
        msg = f"truncated shard {path}: {count} records read, the manifest lists {expected}"
        if not skip_corrupt:
            raise ShardError(msg)
        warnings.warn(msg + " (skipped the rest)", stacklevel=2)


def load_manifest(root: str | Path, name: str = "manifest.json") -> dict:
    path = Path(root) / name
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: expected a manifest written by vjepa-wam-prep")
    return json.loads(path.read_text())


def iter_episodes(
    root: str | Path,
    views: list[str] | None = None,
    keep: Callable[[dict], bool] | None = None,
    skip_corrupt: bool = False,
) -> Iterator[Episode]:
    """Every episode of a converted dataset, in manifest order."""
    root = Path(root)
    for shard in load_manifest(root)["shards"]:
        for key, parts in iter_records(root / shard["path"], keep, shard["episodes"], skip_corrupt):
            try:
                yield decode_episode(key, parts, views)
            except (KeyError, ValueError) as exc:
                raise ShardError(f"shard {root / shard['path']}: episode {key}: {exc}") from exc
