"""The on-disk format of episode and latent shards: deterministic tar members, frame codecs, readers.

Everything that writes or reads a shard goes through this module, so the format is defined once and data
flows one way (converters write shards, the datamodules read them).  A shard is a plain POSIX tar
(WebDataset layout): the members of one record share a key and differ by suffix, ``<key>.<suffix>``.
Episode shards hold one record per episode, ``meta.json`` first (so a reader can drop an episode without
reading its frames), then ``actions.npy`` (T, A) float32, ``state.npy`` (T, S) float32 and one member per
camera view.

Frame codec (per-view member ``<view>.npy`` by default): raw uint8 (T, H, W, 3) arrays.  Lossless, so
cached latents and online-mode clips are computed from exactly the same pixels; decoding is a memory
copy, so the online dataloader spends its CPU on clip slicing instead of video decoding; LeRobot
sources are MP4 already, and re-encoding would add a second lossy generation.  The cost is disk:
LIBERO at 128 px is about 16 MB per demonstration (27 GB for all 1,693).  For very large datasets
(DROID) the ``mp4`` codec (H.264, yuv444p, CRF 18, one keyframe per episode) trades a little fidelity
and decode time for several times less disk (how much depends on the footage).

Tar headers are fixed (mtime 0, uid/gid 0, empty user/group names, mode 0644, GNU format) and the
member order is fixed, so re-writing the same episodes gives byte-identical shards.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import re
import tarfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from vjepa_wam.core.io import atomic_path, read_json, sha256_file, write_video

EPISODE_FORMAT = "vjepa_wam.episodes/1"
META, ACTIONS, STATE = "meta.json", "actions.npy", "state.npy"
EPISODE_MEMBERS = (META, ACTIONS, STATE)  # every episode record has these (and one member per view)
RESERVED_VIEW_NAMES = ("meta", "actions", "state")
_KEY_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_VIEW_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


class ShardError(ValueError):
    """A shard that cannot be read (corrupted, truncated, or inconsistent with its manifest)."""


# -- helpers ---------------------------------------------------------------------------------------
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
    """The array of one ``.npy`` member: what ``np.load`` returns (a fresh, writable array), faster.

    A shard's records repeat a handful of headers (one per member kind), and parsing one is most of ``np.load``'s
    cost on small arrays (its header is a Python literal, read by ``ast.literal_eval``): parsed headers are cached.
    Headers of format version 3 (utf-8), of Fortran order or of object arrays take ``np.load``'s own path.
    """
    if data[:6] == b"\x93NUMPY" and data[6] in (1, 2):
        width = 2 if data[6] == 1 else 4
        start = 8 + width + int.from_bytes(data[8 : 8 + width], "little")
        parsed = _npy_header(bytes(data[:start]))
        if parsed is not None:
            dtype, shape, count = parsed
            if len(data) - start == count * dtype.itemsize:
                return np.frombuffer(data, dtype, count, start).reshape(shape).copy()
    return np.load(io.BytesIO(data), allow_pickle=False)


@functools.lru_cache(maxsize=512)
def _npy_header(header: bytes) -> tuple[np.dtype, tuple[int, ...], int] | None:
    """(dtype, shape, element count) of an npy header, or None where ``np.load`` must read it."""
    buf = io.BytesIO(header)
    version = np.lib.format.read_magic(buf)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    try:
        shape, fortran_order, dtype = read(buf)
    except ValueError:  # a malformed header: np.load raises its own error for it
        return None
    if fortran_order or dtype.hasobject:
        return None
    return dtype, tuple(shape), int(np.prod(shape, dtype=np.int64))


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


def decode_episode(
    key: str, parts: dict[str, bytes], views: list[str] | None = None, shard: str | Path = ""
) -> Episode:
    """Episode from its tar members (suffix -> bytes); ``views`` selects and orders the camera views.

    A record that does not decode raises :class:`ShardError` naming ``shard``, the record and what is wrong.
    """
    where = f"shard {shard}: episode {key}" if shard else f"episode {key}"
    try:
        meta = json.loads(parts[META])
        dec = frame_codec(meta["frame_codec"])
        wanted = meta["views"] if views is None else views
        missing = [v for v in wanted if f"{v}.{dec.suffix}" not in parts]
        if missing:
            raise ShardError(f"{where}: views {missing} missing (stored views: {meta['views']})")
        return Episode(
            episode_id=meta["episode_id"],
            frames={v: dec.decode(parts[f"{v}.{dec.suffix}"]) for v in wanted},
            actions=npy_load(parts[ACTIONS]),
            state=npy_load(parts[STATE]),
            instructions=list(meta["instructions"]),
            fps=float(meta["fps"]),
            source=meta.get("source", {}),
        )
    except ShardError:
        raise
    except KeyError as exc:
        raise ShardError(f"{where}: {exc} missing (members: {sorted(parts)})") from exc
    except ValueError as exc:  # a member that is not what its suffix says (npy header, JSON, video stream)
        raise ShardError(f"{where}: {type(exc).__name__}: {exc}") from exc


# -- deterministic tar writing --------------------------------------------------------------------------
def add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    tar.addfile(info, io.BytesIO(data))


def write_tar_atomic(path: str | Path, members: Iterator[tuple[str, bytes]] | list[tuple[str, bytes]]) -> str:
    """Write members to ``path`` atomically (``vjepa_wam.core.io.atomic_path``); returns the shard's sha256."""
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


class _HashingReader:
    """A read-only file that feeds every byte of the file to sha256 exactly once, in order, whatever is read.

    The tar reader reads members and seeks past the ones it drops; a seek beyond the bytes hashed so far reads
    (and hashes) the gap first, so the hash always covers a prefix of the file and :meth:`hexdigest` finishes it.
    """

    def __init__(self, raw: BinaryIO) -> None:
        self.raw, self.hash, self.pos, self.hashed = raw, hashlib.sha256(), 0, 0

    def _hash_to(self, offset: int | None) -> None:
        self.raw.seek(self.hashed)
        while offset is None or self.hashed < offset:
            block = self.raw.read(1 << 20 if offset is None else min(1 << 20, offset - self.hashed))
            if not block:
                break
            self.hash.update(block)
            self.hashed += len(block)

    def seek(self, offset: int, whence: int = 0) -> int:
        offset = offset + self.pos if whence == 1 else offset
        if whence not in (0, 1):
            raise io.UnsupportedOperation("seek from the end")
        if offset > self.hashed:
            self._hash_to(offset)
        self.raw.seek(offset)
        self.pos = offset
        return offset

    def tell(self) -> int:
        return self.pos

    def read(self, size: int = -1) -> bytes:
        data = self.raw.read(size)
        end = self.pos + len(data)
        if end > self.hashed:  # pos <= hashed always: seeks fill gaps, reads are contiguous
            self.hash.update(memoryview(data)[self.hashed - self.pos :])
            self.hashed = end
        self.pos = end
        return data

    def hexdigest(self) -> str:
        """sha256 of the whole file (hashes what the tar reader left unread, e.g. the end-of-archive padding)."""
        self._hash_to(None)
        self.raw.seek(self.pos)
        return self.hash.hexdigest()


def checksum_problem(path: str | Path, actual: str, expected: str) -> str | None:
    """The one message for a shard whose sha256 is not the manifest's (None when they agree)."""
    if actual == expected:
        return None
    return (
        f"shard {path} is corrupted: its sha256 is {actual[:12]}... but the manifest lists {expected[:12]}... (the "
        "file changed after it was written). Re-copy it, or re-run the vjepa-wam-prep command that wrote it (it "
        "rewrites shards that fail their checksum); skip_corrupt_shards=True (--skip-corrupt-shards) skips it instead"
    )


def verify_shard(path: str | Path, sha256: str) -> str | None:
    """Reads the whole shard once: None if its sha256 is ``sha256``, else the problem (see :func:`checksum_problem`)."""
    try:
        return checksum_problem(path, sha256_file(path), sha256)
    except OSError as exc:
        return f"shard {path} cannot be read: {exc}"


def _record(path: Path, key: str, parts: dict[str, bytes], require: Sequence[str]) -> tuple[str, dict[str, bytes]]:
    missing = [m for m in require if m not in parts]
    if missing:
        raise ShardError(
            f"shard {path}: record {key!r} has no {', '.join(missing)} (its members: "
            f"{', '.join(f'{key}.{s}' for s in sorted(parts)) or 'none'}): not a shard written by vjepa-wam-prep"
        )
    return key, parts


def _keep(keep: Callable[[dict], bool], path: Path, key: str, data: bytes) -> bool:
    try:
        return keep(json.loads(data))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ShardError(f"shard {path}: record {key!r}: {META} is not JSON ({exc})") from exc
    except KeyError as exc:
        raise ShardError(f"shard {path}: record {key!r}: {META} has no field {exc}") from exc


def iter_records(
    path: str | Path,
    keep: Callable[[dict], bool] | None = None,
    expected: int | None = None,
    sha256: str | None = None,
    require: Sequence[str] = (META,),
) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Records (key, {suffix: bytes}) of one shard, in order; any problem raises :class:`ShardError` naming the shard.

    The file is read once, front to back; with ``sha256`` every byte is hashed on the way (the members of dropped
    records too, without decoding them), and the last record is
    yielded only after the whole file matched, so a consumer that keeps a shard's records until the end (stats,
    latents) never keeps those of a corrupted shard.  (Records before the last are yielded as they are read: a
    consumer that must not see any record of a corrupted shard calls :func:`verify_shard` first.)

    Args:
        path: the shard.
        keep: called with a record's decoded ``meta.json`` (its first member); records it rejects
            are skipped without decoding their other members.
        expected: number of records the manifest lists for this shard; fewer means truncation.
        sha256: the shard's checksum in the manifest.
        require: member suffixes every record must have (``meta.json``; the consumer's arrays).
    """
    path = Path(path)
    if not path.is_file():
        raise ShardError(f"shard {path} (listed in the manifest) does not exist")
    count, key, parts, dropping = 0, None, {}, False
    held: tuple[str, dict[str, bytes]] | None = None  # the previous record, yielded once the next one starts
    try:
        with open(path, "rb") as raw:
            reader = _HashingReader(raw) if sha256 is not None else None
            with tarfile.open(fileobj=reader or raw, mode="r:") as tar:
                for info in tar:
                    if not info.isfile():
                        continue
                    k, suffix = split_member(info.name)
                    if k != key:
                        if key is not None:
                            count += 1
                            if held is not None:
                                yield held
                            held = None if dropping else _record(path, key, parts, require)
                        key, parts, dropping = k, {}, False
                    if dropping:
                        continue
                    data = tar.extractfile(info).read()
                    if suffix == META and keep is not None and not _keep(keep, path, k, data):
                        dropping = True
                        continue
                    parts[suffix] = data
            if key is not None:
                count += 1
                if held is not None:
                    yield held
                held = None if dropping else _record(path, key, parts, require)
            problem = None if reader is None else checksum_problem(path, reader.hexdigest(), sha256)
    except (tarfile.TarError, EOFError, OSError, ShardError) as exc:
        raise _read_error(path, exc, sha256) from exc
    if problem or (expected is not None and count != expected):
        raise ShardError(problem or f"truncated shard {path}: {count} records read, the manifest lists {expected}")
    if held is not None:
        yield held


def _read_error(path: Path, exc: Exception, sha256: str | None) -> ShardError:
    """A shard that could not be read, and whether it still is the file its manifest lists."""
    if isinstance(exc, ShardError):
        return ShardError(f"{exc}{_changed(path, sha256)}")
    return ShardError(f"corrupted or truncated shard {path}: {type(exc).__name__}: {exc}{_changed(path, sha256)}")


def _changed(path: Path, sha256: str | None) -> str:
    """Whether a shard that failed to read still is the file its manifest lists (a foreign tar, or a damaged one)."""
    if sha256 is None:
        return ""
    if verify_shard(path, sha256) is None:
        return " (the file matches the manifest's sha256: it was listed like this)"
    return " (the file also fails the manifest's sha256: it changed after it was written)"


def load_manifest(root: str | Path, name: str = "manifest.json") -> dict:
    """An episode manifest, checked to be one (format, and every shard's path, sha256 and episode count)."""
    path = Path(root) / name
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: expected a manifest written by vjepa-wam-prep")
    manifest = read_json(path)
    check_shard_entries(manifest, path, EPISODE_FORMAT, "episodes")
    return manifest


def check_shard_entries(manifest: dict, path: Path, fmt: str, count_key: str) -> None:
    """Raise naming the manifest when it is not of format ``fmt`` or a shard entry lacks path, sha256 or count."""
    if not isinstance(manifest, dict) or manifest.get("format") != fmt:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{path}: format {found!r}, expected {fmt!r}: not a manifest written by vjepa-wam-prep")
    for i, shard in enumerate(manifest.get("shards") or []):
        missing = [k for k in ("path", "sha256", count_key) if k not in shard]
        if missing:
            raise ValueError(f"{path}: shards[{i}] has no {missing}: rewrite it with vjepa-wam-prep")


def iter_episodes(
    root: str | Path, views: list[str] | None = None, keep: Callable[[dict], bool] | None = None
) -> Iterator[Episode]:
    """Every episode of a converted dataset, in manifest order (each shard checked against its sha256)."""
    root = Path(root)
    for shard in load_manifest(root)["shards"]:
        path = root / shard["path"]
        for key, parts in iter_records(path, keep, shard["episodes"], shard["sha256"], EPISODE_MEMBERS):
            yield decode_episode(key, parts, views, shard=path)
