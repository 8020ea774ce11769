"""Run the frozen encoder once over the episode shards and write latent shards (``vjepa-wam-prep latents``).

For every training sample (episode, decision step t, every ``stride`` frames) the clip at the clip
offsets is encoded twice, as in training (docs/reference.md "Frozen visual encoder call"): the context path
(future tokens dropped after patch embedding) and the target path (whole clip, per-token LayerNorm,
future positions).  Latent shard ``i`` holds the samples of episode shard ``i``, written atomically
with a summary beside it, so an interrupted run re-run skips the finished shards (those that still match
their summary's sha256).  Episode shards are checked against their manifest's sha256 as they stream.  Dataloader workers
(``num_workers``) cut clips while the main process encodes batches on the device (CUDA when present,
bf16 autocast there, fp32 on CPU); the format is described in ``vjepa_wam/data/latent_cache.py``.

The same command runs as one rank of many under ``torchrun`` or ``srun`` (detected by Lightning's cluster
environments): rank r of W encodes the episode shards i with i % W == r on its own device, and once every rank
has finished (a gloo barrier with an explicit timeout, ``wait_hours``) rank 0 alone merges the per-shard summaries
into the manifest.  A batch never spans two shards, so a shard's bytes do not depend on which rank, or how many,
encoded it: W ranks write the cache one rank writes.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from tqdm import tqdm

from vjepa_wam.data import latent_cache as lc
from vjepa_wam.data.samples import SampleSpec, action_chunk, clip_video, sample_id
from vjepa_wam.data.shards import (
    EPISODE_MEMBERS,
    ShardError,
    decode_episode,
    iter_records,
    json_bytes,
    load_manifest,
    npy_bytes,
    sha256_file,
    write_tar_atomic,
)
from vjepa_wam.core.io import read_json, write_json_atomic

SHARD_PATTERN = "latents-{:06d}.tar"


class _ClipStream(IterableDataset):
    """Clips of the pending episode shards; worker w takes every W-th shard, then emits an end marker."""

    def __init__(self, root: Path, shards: list[tuple[int, dict]], spec: SampleSpec, views: list[str]) -> None:
        super().__init__()
        self.root, self.shards, self.spec, self.views = root, shards, spec, views

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        for index, shard in self.shards[worker::workers]:
            try:
                order = yield from self._shard_clips(index, shard)
            except ShardError as exc:  # reported by the main process: a worker's traceback would bury it
                yield {"shard": index, "error": str(exc)}
            else:
                yield {"shard": index, "done": order}

    def _shard_clips(self, index: int, shard: dict) -> Iterator[dict]:
        """Clips of one episode shard (checked against its sha256 as it streams); returns how many."""
        order = 0
        path = self.root / shard["path"]
        records = iter_records(path, expected=shard["episodes"], sha256=shard["sha256"], require=EPISODE_MEMBERS)
        for key, parts in records:
            ep = decode_episode(key, parts, self.views, shard=path)
            for t in self.spec.decision_steps(ep.length):
                item = {
                    "shard": index,
                    "order": order,
                    "episode_id": ep.episode_id,
                    "t": t,
                    "instructions": ep.instructions,
                    "state": ep.state[t].astype(np.float32),
                    "video": torch.from_numpy(clip_video(ep, t, self.spec, self.views)),
                }
                if self.spec.chunk:
                    item["actions"], item["mask"] = action_chunk(
                        ep.actions, t, self.spec.chunk, self.spec.action_stride
                    )
                yield item
                order += 1
        return order


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``auto``: CUDA device ``local_rank`` when CUDA is present, else the CPU; anything else as named."""
    if device == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _record(
    item: dict, context_ND: torch.Tensor, target_ND: torch.Tensor, codec: lc.LatentCodec
) -> list[tuple[str, bytes]]:
    key = lc.record_key(item["episode_id"], item["t"])
    ctx, ctx_scale = codec.encode(context_ND)
    tgt, tgt_scale = codec.encode(target_ND)
    meta = {
        "sample_id": sample_id(item["episode_id"], item["t"]),
        "episode_id": item["episode_id"],
        "t": item["t"],
        "instructions": item["instructions"],
        "scales": {"context": ctx_scale, "target": tgt_scale},
    }
    members = [
        (f"{key}.meta.json", json_bytes(meta)),
        (f"{key}.{lc.CONTEXT}", ctx),
        (f"{key}.{lc.TARGET}", tgt),
        (f"{key}.{lc.STATE_MEMBER}", npy_bytes(item["state"])),
    ]
    if "actions" in item:
        members += [
            (f"{key}.{lc.ACTIONS_MEMBER}", npy_bytes(item["actions"])),
            (f"{key}.{lc.MASK_MEMBER}", npy_bytes(item["mask"])),
        ]
    return members


class _Encoder:
    """Batches the clips of each shard apart (a batch never mixes shards), runs both encoder calls, keeps the
    encoded records per shard."""

    def __init__(self, encoder, spec: SampleSpec, device: torch.device, batch_size: int, codec: lc.LatentCodec) -> None:
        self.encoder, self.spec, self.device, self.batch_size, self.codec = encoder, spec, device, batch_size, codec
        self.pending: dict[int, list[dict]] = {}
        self.records: dict[int, dict[int, list]] = {}
        self.shapes: dict[str, list[int]] = {}

    def count(self, shard: int) -> int:
        """Clips of episode shard ``shard`` received so far (encoded or pending)."""
        return len(self.records.get(shard, {})) + len(self.pending.get(shard, []))

    def drop(self, shard: int) -> None:
        """Forgets the clips of ``shard`` (its episode shard turned out to be corrupt)."""
        self.records.pop(shard, None)
        self.pending.pop(shard, None)

    def add(self, item: dict) -> None:
        pending = self.pending.setdefault(item["shard"], [])
        pending.append(item)
        if len(pending) >= self.batch_size:
            self.flush(item["shard"])

    @torch.no_grad()
    def flush(self, shard: int) -> None:
        pending = self.pending.pop(shard, [])
        if not pending:
            return
        video = torch.stack([i["video"] for i in pending]).to(self.device)
        autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.device.type == "cuda")
        with autocast:
            context = self.encoder.encode_context(video, self.spec.context_tubelets).float().cpu()
            target = self.encoder.encode_targets(video, self.spec.context_tubelets).float().cpu()
        self.shapes = {"context": list(context.shape[1:]), "target": list(target.shape[1:])}
        for item, c, t in zip(pending, context, target):
            self.records.setdefault(shard, {})[item["order"]] = _record(item, c, t, self.codec)


def _write_shard(out: Path, index: int, records: dict[int, list], source_shard: dict, shapes: dict) -> dict:
    ordered = [records[i] for i in range(len(records))]
    path = out / "shards" / SHARD_PATTERN.format(index)
    digest = write_tar_atomic(path, (m for rec in ordered for m in rec))
    summary = {
        "path": f"shards/{path.name}",
        "sha256": digest,
        "bytes": path.stat().st_size,
        "samples": len(ordered),
        "episodes": source_shard["episodes"],
        "episode_ids": source_shard["episode_ids"],
        "source": source_shard["path"],
        "shapes": shapes,
    }
    write_json_atomic(path.with_suffix(".json"), summary)
    return summary


def _finished(out: Path, index: int, verify: bool = True) -> dict | None:
    """Latent shard ``index``'s summary when the shard is complete (its size and, with ``verify``, its sha256 match)."""
    tar = out / "shards" / SHARD_PATTERN.format(index)
    summary = tar.with_suffix(".json")
    if tar.is_file() and summary.is_file():
        info = json.loads(summary.read_text())
        if info.get("bytes") == tar.stat().st_size and (not verify or info.get("sha256") == sha256_file(tar)):
            return info  # a shard that fails its checksum is encoded again
    return None


@dataclass(frozen=True)
class Ranks:
    """This process's place among the ranks that share a caching run (``world`` 1: a run of its own)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    def share(self, count: int) -> list[int]:
        """The episode shard indices this rank encodes: every ``world``-th, from ``rank`` (disjoint, deterministic)."""
        return list(range(self.rank, count, self.world))


def join_ranks(wait_hours: float) -> Ranks:
    """This process's :class:`Ranks` under ``torchrun`` or ``srun`` (Lightning's cluster environments read their
    variables); with more than one rank, a gloo process group whose collectives wait up to ``wait_hours``."""
    from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment

    env = next((cls() for cls in (TorchElasticEnvironment, SLURMEnvironment) if cls.detect()), None)
    if env is None or env.world_size() == 1:
        return Ranks()
    ranks = Ranks(env.global_rank(), env.world_size(), env.local_rank())
    if not torch.distributed.is_initialized():
        os.environ.setdefault("MASTER_ADDR", env.main_address)  # torchrun sets both; under srun they are derived
        os.environ.setdefault("MASTER_PORT", str(env.main_port))
        torch.distributed.init_process_group(
            "gloo", init_method="env://", rank=ranks.rank, world_size=ranks.world, timeout=timedelta(hours=wait_hours)
        )
    return ranks


def write_latents(
    root: str | Path,
    encoder: str,
    spec: SampleSpec,
    weights: str | None = None,
    precision: str = "bf16",
    batch_size: int = 8,
    num_workers: int = 0,
    device: str = "auto",
    views: list[str] | None = None,
    image_size: int | None = None,
    skip_corrupt: bool = False,
    wait_hours: float = 24.0,
) -> Path:
    """Encode every sample of the dataset at ``root``; returns the latent cache directory.

    Episode shards are checked against the manifest's sha256 as they stream: one that fails raises
    :class:`ShardError` naming it, or with ``skip_corrupt`` is reported, left out of the cache (listed under
    ``skipped_shards``) and encoded by a later run once it is intact.  Under ``torchrun`` / ``srun`` each rank
    encodes its share of the shards (:class:`Ranks`) and waits up to ``wait_hours`` for the others before rank 0
    writes the manifest; a rank that fails names the episode shard it was encoding.
    """
    from vjepa_wam.encoders import build_encoder

    root = Path(root)
    manifest = load_manifest(root)
    views = list(views or manifest["views"])
    missing = [v for v in views if v not in manifest["views"]]
    if missing:
        raise ValueError(f"{root}: views {missing} not stored (stored views: {manifest['views']})")
    if wait_hours <= 0:
        raise ValueError(f"wait_hours={wait_hours}: expected > 0 (how long a rank waits for the others)")
    codec = lc.latent_codec(precision)
    ranks = join_ranks(wait_hours)
    dev = resolve_device(device, ranks.local_rank)
    overrides = {} if image_size is None else {"resolution": image_size}
    enc = build_encoder(encoder, weights=weights, device=dev, **overrides)
    identity = enc.identity()
    out = lc.latent_dir(root, encoder, identity["key"], precision)
    _claim_geometry(out, _geometry(spec, views))
    shards = [(i, manifest["shards"][i]) for i in ranks.share(len(manifest["shards"]))]
    pending = [(i, s) for i, s in shards if _finished(out, i) is None]
    total = sum(len(spec.decision_steps(n)) for _, s in pending for n in s["lengths"])
    worker = _Encoder(enc, spec, dev, batch_size, codec)
    loader = DataLoader(_ClipStream(root, pending, spec, views), batch_size=None, num_workers=num_workers)
    rank = f" rank {ranks.rank}/{ranks.world}" if ranks.world > 1 else ""
    with tqdm(total=total, desc=f"latents {encoder}{rank}", unit="sample", position=ranks.rank) as bar:
        _encode(loader, worker, out, manifest["shards"], bar, skip_corrupt, rank)
    if ranks.world > 1:  # every rank's shards are written (or it failed: then this raises, naming no manifest)
        torch.distributed.monitored_barrier(timeout=timedelta(hours=wait_hours), wait_all_ranks=True)
    if ranks.rank == 0:
        _merge(root, out, identity, precision, spec, views, manifest["shards"])
    if ranks.world > 1:
        torch.distributed.barrier()  # the manifest is written before any rank returns
    return out


def _encode(loader, worker: _Encoder, out: Path, shards: list[dict], bar: tqdm, skip_corrupt: bool, rank: str):
    """Encodes the loader's clips, writing each latent shard once all of its clips are encoded; an episode shard
    that is corrupt is reported and left out (``skip_corrupt``) or raises :class:`ShardError`; any other failure
    is raised naming the episode shard whose clips were being encoded."""
    done: dict[int, int] = {}
    index = None
    try:
        for item in loader:
            index = item["shard"]
            if "error" in item:
                worker.drop(index)
                if not skip_corrupt:
                    raise ShardError(item["error"])
                tqdm.write(f"skipping shard: {item['error']}", file=sys.stderr)
            elif "done" in item:
                done[index] = item["done"]
            else:
                worker.add(item)
                bar.update(1)
            for finished in [i for i, n in done.items() if worker.count(i) == n]:
                worker.flush(finished)
                _write_shard(out, finished, worker.records.pop(finished, {}), shards[finished], worker.shapes)
                del done[finished]
    except ShardError:
        raise
    except Exception as exc:
        where = "" if index is None else f" on episode shard {shards[index]['path']} (index {index})"
        raise RuntimeError(f"latent caching{rank} failed{where}: {exc}") from exc


def _merge(root: Path, out: Path, identity: dict, precision: str, spec: SampleSpec, views: list[str],
           shards: list[dict]) -> None:
    """Rank 0, once every rank is done: the manifest from the per-shard summaries (an episode shard without a
    finished latent shard was skipped as corrupt), and the temporary files of killed writers removed."""
    summaries = {i: s for i in range(len(shards)) if (s := _finished(out, i, verify=False)) is not None}
    skipped = [shards[i]["path"] for i in range(len(shards)) if i not in summaries]
    for stale in (out / "shards").glob("*.tmp"):
        stale.unlink()
    latent_manifest = _manifest(root, identity, precision, spec, views, summaries, out)
    write_json_atomic(out / "manifest.json", latent_manifest | {"skipped_shards": skipped})


def _spec_json(spec: SampleSpec) -> dict:
    """The sample spec as the manifest's ``spec`` records it."""
    return {
        "clip_offsets": list(spec.clip_offsets),
        "context_frames": spec.context_frames,
        "chunk": spec.chunk,
        "decision_stride": spec.decision_stride,
        "action_stride": spec.action_stride,
    }


def _geometry(spec: SampleSpec, views: list[str]) -> dict:
    """What a cache's samples are cut by: a resume with other values would mix two layouts in one directory."""
    return {**_spec_json(spec), "views": list(views)}


def _claim_geometry(out: Path, geometry: dict) -> None:
    """Records ``geometry`` in ``out/geometry.json`` before the first shard is written, and refuses to resume a cache
    written with another one (its shards are kept as they are: finished shards are never re-encoded in place)."""
    recorded = out / "geometry.json"
    stored = None
    if recorded.is_file():
        stored = read_json(recorded)
    elif (out / "manifest.json").is_file():  # a cache written before geometry.json existed
        manifest = read_json(out / "manifest.json")
        stored = {**manifest["spec"], "views": manifest["views"]}
    if stored is not None and stored != geometry:
        changed = "; ".join(
            f"{k}: cached {stored.get(k)} vs requested {v}" for k, v in geometry.items() if stored.get(k) != v
        )
        raise ValueError(
            f"latent cache {out} holds samples of another geometry ({changed}): pass the cached "
            "options, or delete that directory to encode the dataset again"
        )
    (out / "shards").mkdir(parents=True, exist_ok=True)
    if not recorded.is_file():
        write_json_atomic(recorded, geometry)


def _manifest(
    root: Path,
    identity: dict,
    precision: str,
    spec: SampleSpec,
    views: list[str],
    summaries: dict,
    out: Path,
) -> dict:
    ordered = [summaries[i] for i in sorted(summaries)]
    shapes = next((s["shapes"] for s in ordered if s.get("shapes")), None)
    if shapes is None:  # shards of a cache whose summaries predate their shapes: the previous manifest has them
        shapes = json.loads((out / "manifest.json").read_text())["shapes"] if (out / "manifest.json").is_file() else {}
    samples = sum(s["samples"] for s in ordered)
    return {
        "format": lc.LATENT_FORMAT,
        "encoder": json.loads(json.dumps(identity)),
        "precision": precision,
        "spec": _spec_json(spec),
        "views": views,
        "shapes": shapes,
        "samples": samples,
        "bytes_per_sample": (sum(s["bytes"] for s in ordered) / samples) if samples else 0.0,
        "episodes_manifest_sha256": hashlib.sha256((root / "manifest.json").read_bytes()).hexdigest(),
        "shards": ordered,
    }
