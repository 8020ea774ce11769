"""Validated, atomic, resumable writing of episode shards and their manifest.

A converter is an :class:`EpisodeSource`: a deterministic list of lightweight episode references and
a ``load(ref) -> Episode`` that reads and checks one of them.  Sources list their episodes task by task
(one LIBERO file per task, one demo file per instruction), and a streaming loader's shuffle buffer holds
only a few shards, so ``shuffle_seed`` can put the references in a seeded random order first, which mixes
tasks within every shard (``None``, the default, keeps the source's order).  Shard ``i`` holds references
``[i * shard_size, (i + 1) * shard_size)`` of that order, which ``shards/order.json`` records, so the
shard an episode lands in never depends on what was written before: an interrupted run re-run skips every
shard whose tar and summary both exist and rewrites the rest, and the result is byte-identical to an
uninterrupted run.  Each shard is written to ``<name>.tmp`` and renamed; its summary
(``episodes-%06d.json``) is written after it, so a shard without a summary is treated as unfinished.  The
manifest is assembled from the summaries at the end.

Validation raises :class:`EpisodeError` (a ValueError naming file, episode and key); with
``skip_bad`` the episode is reported on stderr, recorded under ``skipped`` in the manifest, and left out.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from vjepa_wam.data.shards import (
    EPISODE_FORMAT,
    Episode,
    encode_episode,
    sha256_file,
    write_tar_atomic,
)
from vjepa_wam.io import write_json_atomic

SHARD_PATTERN = "episodes-{:06d}.tar"


class EpisodeError(ValueError):
    """A bad episode in a source dataset; the message names file, episode and key."""

    def __init__(self, file: str | Path, episode: str | int, key: str | None, problem: str) -> None:
        self.file, self.episode, self.key, self.problem = str(file), str(episode), key, problem
        where = f"{file}: episode {episode}" + (f": key {key!r}" if key else "")
        super().__init__(f"{where}: {problem}")


class EpisodeSource(Protocol):
    """What a converter provides to :func:`write_dataset`."""

    name: str

    def refs(self) -> Sequence[Any]:
        """Deterministic, ordered episode references (cheap: no frames loaded)."""

    def load(self, ref: Any) -> Episode:
        """Read and validate one episode; raise :class:`EpisodeError` on bad input."""

    def describe(self) -> dict:
        """Static manifest fields of this source (layout, preset, image orientation); checksums of the
        source files travel with each episode (``Episode.source["files"]``)."""


# -- validation --------------------------------------------------------------------------------------
def check_fps(
    declared: float, measured: float, file: str | Path, episode: str | int, key: str, rtol: float = 0.05
) -> None:
    """Declared vs measured frame rate (LeRobot ports sometimes declare 10 Hz for 20 Hz data)."""
    if not math.isfinite(measured) or abs(measured - declared) > rtol * declared:
        raise EpisodeError(file, episode, key, f"declared fps {declared:g} but the data measures {measured:.3g} fps")


def measured_fps(timestamps_T: np.ndarray) -> float:
    """Frame rate from per-frame timestamps in seconds (median step; inf for a single frame)."""
    steps = np.diff(np.asarray(timestamps_T, dtype=np.float64).reshape(-1))
    return float(1.0 / np.median(steps)) if steps.size and np.median(steps) > 0 else float("inf")


def _check_array(x: Any, file: str, episode: str, key: str, length: int, ndim: int, kind: str, dim: int | None) -> None:
    if not isinstance(x, np.ndarray):
        raise EpisodeError(file, episode, key, f"expected an array, got {type(x).__name__}")
    if x.ndim != ndim or x.shape[0] != length:
        raise EpisodeError(
            file, episode, key, f"shape {tuple(x.shape)}: expected {ndim} dims with {length} frames first"
        )
    if x.dtype.kind not in kind:
        raise EpisodeError(
            file, episode, key, f"dtype {x.dtype}: expected {'uint8' if kind == 'u' else 'floating point'}"
        )
    if dim is not None and x.shape[-1] != dim:
        raise EpisodeError(file, episode, key, f"shape {tuple(x.shape)}: expected last dimension {dim}")


def validate_episode(
    ep: Episode,
    file: str | Path,
    state_dim: int | None = None,
    action_dim: int | None = None,
    keys: dict[str, str] | None = None,
) -> Episode:
    """Check lengths, dtypes, shapes and finiteness; ``keys`` maps 'actions'/'state'/view to source key names."""
    file, names = str(file), keys or {}
    length = int(ep.state.shape[0]) if isinstance(ep.state, np.ndarray) and ep.state.ndim else 0
    if length == 0:
        raise EpisodeError(file, ep.episode_id, names.get("state", "state"), "empty episode (0 frames)")
    _check_array(ep.state, file, ep.episode_id, names.get("state", "state"), length, 2, "f", state_dim)
    _check_array(ep.actions, file, ep.episode_id, names.get("actions", "actions"), length, 2, "f", action_dim)
    for view, frames in ep.frames.items():
        key = names.get(view, view)
        _check_array(frames, file, ep.episode_id, key, length, 4, "u", 3)
        if frames.dtype != np.uint8:
            raise EpisodeError(file, ep.episode_id, key, f"dtype {frames.dtype}: expected uint8")
    for name, x in (("actions", ep.actions), ("state", ep.state)):
        bad = ~np.isfinite(x)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise EpisodeError(
                file, ep.episode_id, names.get(name, name), f"non-finite value {x[t, d]} at frame {t}, dim {d}"
            )
    if not ep.instructions or not all(isinstance(s, str) and s.strip() for s in ep.instructions):
        raise EpisodeError(
            file, ep.episode_id, names.get("instruction", "instruction"), f"no instruction ({ep.instructions!r})"
        )
    ep.actions, ep.state = ep.actions.astype(np.float32), ep.state.astype(np.float32)
    return ep


# -- writing -------------------------------------------------------------------------------------------
def _episode_summary(ep: Episode, codec: str) -> dict:
    return {
        "episode_id": ep.episode_id,
        "length": ep.length,
        "instructions": ep.instructions,
        "fps": ep.fps,
        "views": {v: {"shape": list(f.shape[1:]), "dtype": str(f.dtype), "codec": codec} for v, f in ep.frames.items()},
        "actions": list(ep.actions.shape[1:]),
        "state": list(ep.state.shape[1:]),
        "source_files": dict(ep.source.get("files", {})),
    }


def _write_shard(source: EpisodeSource, refs: Sequence[Any], path: Path, codec: str, skip_bad: bool, bar: tqdm) -> dict:
    episodes, skipped = [], []

    def members() -> Iterator[tuple[str, bytes]]:
        for ref in refs:
            try:
                ep = source.load(ref)
            except EpisodeError as exc:
                if not skip_bad:
                    raise
                tqdm.write(f"skipping bad episode: {exc}", file=sys.stderr)
                skipped.append({"file": exc.file, "episode": exc.episode, "key": exc.key, "problem": exc.problem})
            else:
                episodes.append(_episode_summary(ep, codec))
                yield from encode_episode(ep, codec)
            bar.update(1)

    digest = write_tar_atomic(path, members())
    return {
        "path": f"shards/{path.name}",
        "sha256": digest,
        "bytes": path.stat().st_size,
        "episodes": len(episodes),
        "frames": sum(e["length"] for e in episodes),
        "episode_list": episodes,
        "skipped": skipped,
    }


def _finished_summary(tar: Path, summary: Path) -> dict | None:
    if not (tar.is_file() and summary.is_file()):
        return None
    info = json.loads(summary.read_text())
    return info if info.get("bytes") == tar.stat().st_size else None


def _consistent(values: list, what: str) -> Any:
    distinct = sorted({json.dumps(v, sort_keys=True) for v in values})
    if len(distinct) > 1:
        raise ValueError(f"episodes disagree on {what}: {distinct[:4]}")
    return json.loads(distinct[0]) if distinct else None


def build_manifest(
    source: EpisodeSource, summaries: list[dict], shard_size: int, codec: str, shuffle_seed: int | None = None
) -> dict:
    eps = [e for s in summaries for e in s["episode_list"]]
    fps = sorted({e["fps"] for e in eps})
    return {
        "format": EPISODE_FORMAT,
        "converter": source.name,
        "episodes": len(eps),
        "frames": sum(e["length"] for e in eps),
        "fps": fps[0] if len(fps) == 1 else fps,
        "views": list(_consistent([list(e["views"]) for e in eps], "views") or []),
        "keys": {
            "actions": {
                "shape": [None, *(_consistent([e["actions"] for e in eps], "action shape") or [])],
                "dtype": "float32",
            },
            "state": {
                "shape": [None, *(_consistent([e["state"] for e in eps], "state shape") or [])],
                "dtype": "float32",
            },
            "frames": {
                v: {"shape": [None, *spec["shape"]], "dtype": spec["dtype"], "codec": spec["codec"]}
                for v, spec in (_consistent([e["views"] for e in eps], "frame shapes") or {}).items()
            },
        },
        "instructions": sorted({s for e in eps for s in e["instructions"]}),
        "frame_codec": codec,
        "shard_size": shard_size,
        "shuffle_seed": shuffle_seed,
        "shards": [
            {k: s[k] for k in ("path", "sha256", "bytes", "episodes", "frames")}
            | {
                "episode_ids": [e["episode_id"] for e in s["episode_list"]],
                "lengths": [e["length"] for e in s["episode_list"]],
            }
            for s in summaries
        ],
        "skipped": [k for s in summaries for k in s["skipped"]],
        "source": source.describe(),
        "source_files": dict(sorted({k: v for e in eps for k, v in e["source_files"].items()}.items())),
    }


ORDER_FILE = "order.json"


def episode_order(count: int, shuffle_seed: int | None) -> list[int]:
    """Indices of the source's references in shard order: a seeded permutation, or the source order for None."""
    if shuffle_seed is None:
        return list(range(count))
    return [int(i) for i in np.random.default_rng(shuffle_seed).permutation(count)]


def _check_order(shard_dir: Path, order: dict) -> None:
    """Record the episode order of a new dataset; refuse to resume one written in another order."""
    path = shard_dir / ORDER_FILE
    if path.is_file():
        found = json.loads(path.read_text())
    elif any(shard_dir.glob("episodes-*.json")):  # written before the order was recorded: source order
        found = {"shuffle_seed": None, "episodes": order["episodes"]}
    else:
        found = order
    if found != order:
        raise ValueError(
            f"{path}: the shards there were written in episode order {found}, this run asks for {order}; "
            "resuming would mix the two orders (episodes twice or missing). Use the same --shuffle-seed "
            "(none for the source's order) or write to an empty --out"
        )
    if not path.is_file():
        write_json_atomic(path, order)


def write_dataset(
    source: EpisodeSource,
    out: str | Path,
    shard_size: int = 16,
    skip_bad: bool = False,
    codec: str = "npy",
    shuffle_seed: int | None = None,
) -> dict:
    """Convert every episode of ``source`` into ``<out>/shards/episodes-%06d.tar`` + ``<out>/manifest.json``.

    Episodes go into shards in the source's order, or in the seeded random order of ``shuffle_seed``.
    Resumable: finished shards (tar + summary) are kept as they are.  Returns the manifest.
    """
    if shard_size < 1:
        raise ValueError(f"shard size must be >= 1, got {shard_size}")
    out = Path(out)
    shard_dir = out / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    listed = list(source.refs())
    if not listed:
        raise ValueError(f"{source.name}: no episodes found in the source")
    _check_order(shard_dir, {"shuffle_seed": shuffle_seed, "episodes": len(listed)})
    refs = [listed[i] for i in episode_order(len(listed), shuffle_seed)]
    n_shards = math.ceil(len(refs) / shard_size)
    summaries = []
    with tqdm(total=len(refs), desc=source.name, unit="ep") as bar:
        for i in range(n_shards):
            chunk = refs[i * shard_size : (i + 1) * shard_size]
            tar, summary_path = (
                shard_dir / SHARD_PATTERN.format(i),
                shard_dir / SHARD_PATTERN.format(i).replace(".tar", ".json"),
            )
            summary = _finished_summary(tar, summary_path)
            if summary is None:
                summary = _write_shard(source, chunk, tar, codec, skip_bad, bar)
                write_json_atomic(summary_path, summary)
            else:
                bar.update(len(chunk))
            summaries.append(summary)
    for stale in shard_dir.glob("*.tmp"):
        stale.unlink()
    manifest = build_manifest(source, summaries, shard_size, codec, shuffle_seed)
    if manifest["episodes"] == 0:
        raise ValueError(f"{source.name}: every episode was skipped as bad; see 'skipped' in {shard_dir}/*.json")
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


class FileHashes:
    """sha256 of source files relative to a root, each computed once."""

    def __init__(self, root: str | Path) -> None:
        self.root, self._cache = Path(root), {}

    def __call__(self, path: str | Path) -> tuple[str, str]:
        path = Path(path)
        rel = path.relative_to(self.root).as_posix() if path.is_relative_to(self.root) else path.name
        if rel not in self._cache:
            self._cache[rel] = sha256_file(path)
        return rel, self._cache[rel]
