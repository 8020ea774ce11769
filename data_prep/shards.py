"""Validated, atomic, resumable writing of episode shards and their manifest.

A converter is an :class:`EpisodeSource`: a deterministic list of lightweight episode references and
a ``load(ref) -> Episode`` that reads and checks one of them.  Sources list their episodes task by task
(one LIBERO file per task, one demo file per instruction), and a streaming loader's shuffle buffer holds
only a few shards, so ``shuffle_seed`` can put the references in a seeded random order first, which mixes
tasks within every shard (``None``, the default, keeps the source's order).  Shard ``i`` holds references
``[i * shard_size, (i + 1) * shard_size)`` of that order, so the shard an episode lands in never depends on
what was written before, and the result of a resumed run is byte-identical to an uninterrupted one.

``shards/order.json`` records the plan (the references' keys, their order, shard size and frame codec) once
the first shard is finished.  A re-run with the same plan keeps every finished shard whose tar still matches
its summary's sha256 and whose source files are unchanged (a shard that skipped bad episodes is written again,
so a fixed file is picked up) and writes the rest.  A re-run with another plan (a bad file removed, another
``--shuffle-seed``) starts over when the previous conversion never finished, and is refused when it did (a
finished dataset is never rewritten in another order).  Each shard is written to ``<name>.tmp`` and renamed;
a failure removes the temp file; its summary (``episodes-%06d.json``) is written after it, so a shard without
a summary is treated as unfinished.  The manifest is assembled from the summaries at the end.

Validation raises :class:`EpisodeError` (a ValueError naming file, episode and key); with
``skip_bad`` the episode is reported on stderr, recorded under ``skipped`` in the manifest, and left out.
"""

from __future__ import annotations

import hashlib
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
from vjepa_wam.core.io import read_json, write_json_atomic

SHARD_PATTERN = "episodes-{:06d}.tar"


class EpisodeError(ValueError):
    """A bad episode in a source dataset; the message names file, episode and key."""

    def __init__(self, file: str | Path, episode: str | int, key: str | None, problem: str) -> None:
        self.file, self.episode, self.key, self.problem = str(file), str(episode), key, problem
        where = f"{file}: episode {episode}" + (f": key {key!r}" if key else "")
        super().__init__(f"{where}: {problem}")


class EpisodeSource(Protocol):
    """What a converter provides to :func:`write_dataset`.

    ``hashes`` computes the sha256 of the source files (relative to the source root) that episodes list in
    ``Episode.source["files"]``; a resumed conversion re-checks them to find shards whose sources changed.
    """

    name: str
    hashes: FileHashes

    def refs(self) -> Sequence[Any]:
        """Deterministic, ordered episode references (cheap: no frames loaded), each with a ``key`` (str) that
        names it the same way in every run (file relative to the source root and demo, episode index)."""

    def load(self, ref: Any) -> Episode:
        """Read and validate one episode; raise :class:`EpisodeError` on bad input."""

    def describe(self) -> dict:
        """Static manifest fields of this source (layout, preset, image orientation); checksums of the
        source files travel with each episode (``Episode.source["files"]``)."""


# -- validation --------------------------------------------------------------------------------------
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
    rows: tuple[str, dict[str, int]] = ("frame", {}),
) -> Episode:
    """Check lengths, dtypes, shapes and finiteness; ``keys`` maps 'actions'/'state'/view to source key names.

    ``rows`` says how a position is reported in the source's own indexing: its word and, per array, the offset of
    the source row of episode frame 0 (a LIBERO file stored observation-after-action drops its first action:
    ``("row", {"actions": 1})``).
    """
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
            word, offsets = rows
            raise EpisodeError(file, ep.episode_id, names.get(name, name),
                               f"non-finite value {x[t, d]} at {word} {t + offsets.get(name, 0)}, dim {d}")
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


def _finished_summary(tar: Path, summary: Path, source: EpisodeSource) -> dict | None:
    """The summary of a finished shard that can be kept as it is, else None (the shard is written again)."""
    if not (tar.is_file() and summary.is_file()):
        return None
    info = json.loads(summary.read_text())
    if info.get("bytes") != tar.stat().st_size or info.get("sha256") != sha256_file(tar):
        tqdm.write(f"rewriting {tar}: it fails its summary's sha256", file=sys.stderr)
        return None
    if info["skipped"]:  # its bad episodes may have been fixed since
        return None
    changed = sorted(
        {rel for e in info["episode_list"] for rel, d in e["source_files"].items() if source.hashes.current(rel) != d}
    )
    if changed:
        tqdm.write(f"rewriting {tar}: its source files changed ({', '.join(changed[:3])})", file=sys.stderr)
        return None
    return info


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


def conversion_plan(listed: Sequence[Any], shuffle_seed: int | None, shard_size: int, codec: str) -> dict:
    """What decides each shard's content (``shards/order.json``): the source's references (``listed``, in the
    source's order), the order the seed puts them in, and how they are packed."""
    keys = json.dumps([ref.key for ref in listed]).encode()
    return {
        "shuffle_seed": shuffle_seed,
        "episodes": len(listed),
        "refs_sha256": hashlib.sha256(keys).hexdigest(),
        "shard_size": shard_size,
        "frame_codec": codec,
    }


def _claim_plan(out: Path, plan: dict) -> None:
    """Checks ``plan`` against the one the shards under ``out`` were written with.

    The same plan resumes.  Another plan refuses a finished dataset (one with a manifest) and otherwise discards
    the unfinished conversion's shards: they hold other episodes than this run would put there.
    """
    path = out / "shards" / ORDER_FILE
    found = read_json(path) if path.is_file() else None
    if found == plan:
        return
    if (out / "manifest.json").is_file():
        if found is None:
            raise ValueError(
                f"{out}: a converted dataset without shards/{ORDER_FILE}, so its episode order is unknown: convert "
                "into an empty --out (or delete this one)"
            )
        differs = "; ".join(
            "the source lists other episodes" if k == "refs_sha256" else f"{k} {found.get(k)!r} there, {v!r} now"
            for k, v in plan.items()
            if found.get(k) != v
        )
        raise ValueError(
            f"{path}: the dataset at {out} was converted with another episode list or order ({differs}); "
            f"resuming would mix the two (episodes twice or missing): pass the same source and options "
            f"(--shuffle-seed, --shard-size, --frame-codec), or convert into an empty --out"
        )
    stale = sorted(p for p in (out / "shards").glob("episodes-*") if p.suffix in (".tar", ".json"))
    if stale:
        tqdm.write(
            f"{out}: discarding {len(stale)} files of an unfinished conversion of another episode list or order",
            file=sys.stderr,
        )
    for file in stale:
        file.unlink()
    path.unlink(missing_ok=True)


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
    Resumable and re-runnable after a failure (see the module docstring).  Returns the manifest.
    """
    if shard_size < 1:
        raise ValueError(f"shard size must be >= 1, got {shard_size}")
    out = Path(out)
    shard_dir = out / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    for stale in shard_dir.glob("*.tmp"):  # a killed run's partial shard
        stale.unlink()
    listed = list(source.refs())
    if not listed:
        raise ValueError(f"{source.name}: no episodes found in the source")
    refs = [listed[i] for i in episode_order(len(listed), shuffle_seed)]
    plan = conversion_plan(listed, shuffle_seed, shard_size, codec)
    _claim_plan(out, plan)
    summaries = []
    with tqdm(total=len(refs), desc=source.name, unit="ep") as bar:
        for i in range(math.ceil(len(refs) / shard_size)):
            chunk = refs[i * shard_size : (i + 1) * shard_size]
            tar = shard_dir / SHARD_PATTERN.format(i)
            summary_path = tar.with_suffix(".json")
            summary = _finished_summary(tar, summary_path, source)
            if summary is None:
                summary = _write_shard(source, chunk, tar, codec, skip_bad, bar)
                write_json_atomic(summary_path, summary)
            else:
                bar.update(len(chunk))
            if not (shard_dir / ORDER_FILE).is_file():  # recorded with the first finished shard
                write_json_atomic(shard_dir / ORDER_FILE, plan)
            summaries.append(summary)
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

    def current(self, rel: str) -> str | None:
        """sha256 of ``root/rel`` as it is now (None when it no longer exists), computed once per run."""
        path = self.root / rel
        return self(path)[1] if path.is_file() else None
