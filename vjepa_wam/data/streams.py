"""WebDataset sample streams behind the datamodules: shard lists -> records -> samples -> batches.

One :class:`SampleStream` per split.  Shards are listed with WebDataset (``SimpleShardList`` for a
finite epoch, ``ResampledShards`` for a resampled one), split by node (rank) and by dataloader worker,
read record by record and checked against the manifest's sha256 as they stream (a corrupted, truncated or
foreign shard raises naming it; with ``skip_corrupt`` each shard is verified before its first record is read,
and one that fails is skipped with a warning), turned into samples, shuffled through a buffer and batched in
the worker.

* finite mode (``nbatches=None``): every sample of this rank's shards exactly once per epoch (rank r
  takes shards r, r + world, ...; worker w of those every W-th); with ``shard_shuffle`` the shard list is
  permuted each epoch first, the same permutation on every rank and worker (seeded by seed and epoch only),
  so the ranks' shards stay disjoint;
* resampled mode: each worker draws shards with replacement and stops after ``nbatches`` batches
  (``with_epoch``), so every rank yields the same number of batches and DDP never stalls.

Every random choice (shard draw, shuffle, augmentation) comes from generators seeded by (seed, rank,
worker, epoch), so a stream is deterministic for a seed.  :class:`EpochLoader` advances the epoch in
the main process before workers start, so successive epochs differ; an epoch's stream is the same read
in-process or by one dataloader worker, and in a process resumed at that epoch (``SampleStream.stream_epoch``).

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import itertools
import json
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import webdataset as wds
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from vjepa_wam.core import constants as K
from vjepa_wam.data import latent_cache as lc
from vjepa_wam.data.normalization import Normalizer
from vjepa_wam.data.samples import SampleSpec, augment_clip, choose_instruction, clip_video, low_dim_sample
from vjepa_wam.data.shards import (
    EPISODE_MEMBERS,
    META,
    ShardError,
    decode_episode,
    iter_records,
    npy_load,
    verify_shard,
)


@dataclass
class StreamConfig:
    """Everything a worker needs to produce batches (picklable).

    Args:
        shards: (path, expected record count, sha256) per shard, in manifest order.
        mode: ``online`` (episode shards -> VIDEO) or ``cached`` (latent shards -> latents).
        spec: sample geometry.
        views: camera views in model order.
        normalizer: action / state normalization.
        text: prompt-embedding cache.
        batch_size: samples per batch.
        seed: base seed.
        shuffle_buffer: samples held for shuffling (0: stream order).
        nbatches: batches per worker per epoch (resampled mode), None = finite mode.
        rank / world_size: this process's DDP rank and the world size.
        keep_episode: predicate on episode ids (train / validation split).
        augment: DROID crop + rotation (online mode only).
        skip_corrupt: verify each shard before reading it and warn and skip one that fails its checksum or cannot be
            read, instead of raising.
        latent_codec: precision name of the cached latents.
        workers: dataloader workers (a resampled epoch has ``nbatches * max(1, workers)`` batches per rank).
        shard_shuffle: finite mode: permute the shard order each epoch (training); False keeps manifest order.
    """

    shards: list[tuple[str, int, str]]
    mode: str
    spec: SampleSpec
    views: list[str]
    normalizer: Normalizer
    text: lc.TextTokenCache
    batch_size: int
    seed: int = 7
    shuffle_buffer: int = 256
    nbatches: int | None = None
    rank: int = 0
    world_size: int = 1
    keep_episode: Callable[[str], bool] | None = None
    augment: bool = False
    skip_corrupt: bool = False
    latent_codec: str = "bf16"
    workers: int = 0
    shard_shuffle: bool = False


class KeepAll:
    def __call__(self, episode_id: str) -> bool:
        return True


class SplitFilter:
    """Deterministic train / validation split of episode ids (a hash, independent of the seed)."""

    def __init__(self, fraction: float, validation: bool) -> None:
        self.fraction, self.validation = fraction, validation

    def __call__(self, episode_id: str) -> bool:
        from vjepa_wam.data.samples import _hash_int

        is_val = (_hash_int("val-split", episode_id) % 1_000_000) < self.fraction * 1_000_000
        return is_val == self.validation


def buffer_shuffle(items: Iterator, size: int, rng: np.random.Generator) -> Iterator:
    """Reservoir-style shuffle buffer: emit a random held item each time the buffer is full."""
    if size <= 1:
        yield from items
        return
    buf: list = []
    for item in items:
        buf.append(item)
        if len(buf) >= size:
            j = int(rng.integers(len(buf)))
            buf[j], buf[-1] = buf[-1], buf[j]
            yield buf.pop()
    order = rng.permutation(len(buf))
    for j in order:
        yield buf[j]


class SampleStream(IterableDataset):
    """Batches of one split (see the module docstring)."""

    def __init__(self, cfg: StreamConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.epoch = 0  # advanced by EpochLoader in the main process
        self._local_iter = 0  # advanced in the worker (persistent workers)

    def __len__(self) -> int:
        if self.cfg.nbatches is None:
            raise TypeError("a finite SampleStream has no length (episode lengths decide it)")
        return self.cfg.nbatches * max(1, self.cfg.workers)

    # -- seeding ---------------------------------------------------------------------------------
    def stream_epoch(self) -> int:
        """The epoch this pass belongs to, the same in-process, in fresh workers and in persistent workers.

        In-process, ``epoch`` is it (set by :class:`EpochLoader`, also on resume).  A worker holds a copy of the
        stream made when it started, so ``epoch`` is the one it started in, and ``_local_iter`` counts its passes
        (always 1 for a fresh worker).
        """
        if get_worker_info() is None:
            return self.epoch
        return self.epoch + self._local_iter - 1

    def _rng(self, stage: int) -> np.random.Generator:
        info = get_worker_info()
        worker = info.id if info is not None else 0
        epoch = self.stream_epoch()
        # The epoch enters twice: earlier versions seeded with (epoch, passes so far), equal in an uninterrupted
        # in-process run, so those runs keep their streams.
        return np.random.default_rng([self.cfg.seed, self.cfg.rank, worker, epoch, epoch, stage])

    # -- stages -----------------------------------------------------------------------------------
    def _shard_urls(self) -> Iterator[str]:
        cfg = self.cfg
        urls = [p for p, _, _ in cfg.shards]
        if cfg.nbatches is not None:  # resampled: each (rank, worker) draws its own sequence
            if len(urls) >= cfg.world_size:  # split by node first, so ranks read disjoint shards
                urls = urls[cfg.rank :: cfg.world_size]
            else:
                warnings.warn(
                    f"{len(urls)} shards for {cfg.world_size} ranks: ranks resample overlapping shards", stacklevel=2
                )
            seed = int(self._rng(0).integers(2**31))
            source = wds.ResampledShards(urls, seed=seed, worker_seed=_zero, deterministic=True)
            yield from (s["url"] for s in source)
            return
        if cfg.shard_shuffle:  # one permutation for all ranks and workers: their slices stay disjoint
            order = np.random.default_rng([cfg.seed, self.stream_epoch(), 3]).permutation(len(urls))
            urls = [urls[i] for i in order]
        listed = (s["url"] for s in wds.SimpleShardList(urls))
        by_node = itertools.islice(listed, cfg.rank, None, cfg.world_size)
        yield from (s["url"] for s in wds.split_by_worker({"url": u} for u in by_node))

    def _records(self) -> Iterator[tuple[str, str, dict[str, bytes]]]:
        """(shard, key, members) of every record of this pass's shards that the split keeps."""
        listed = {path: (count, sha256) for path, count, sha256 in self.cfg.shards}
        keep = self.cfg.keep_episode or KeepAll()
        empty_draws = 0  # a resampled stream over shards that hold nothing for this split would never end
        for url in self._shard_urls():
            count = 0
            for key, parts in self._shard_records(url, *listed[url], lambda m: keep(m["episode_id"])):
                count += 1
                yield url, key, parts
            empty_draws = 0 if count else empty_draws + 1
            if empty_draws > 10 * len(listed) + 10:
                raise ValueError(
                    f"no samples for this split in {len(listed)} shards (e.g. {url}): check val_fraction"
                )

    def _shard_records(self, url: str, expected: int, sha256: str, keep: Callable[[dict], bool]) -> Iterator:
        require = EPISODE_MEMBERS if self.cfg.mode == "online" else lc.latent_members(self.cfg.spec.chunk)
        if not self.cfg.skip_corrupt:  # hashed as it streams: a mismatch raises at the end of the shard
            yield from iter_records(url, keep, expected, sha256, require)
            return
        problem = verify_shard(url, sha256)  # read once before any record, so a corrupt shard is skipped whole
        if problem is not None:
            warnings.warn(f"{problem} (skipped)", stacklevel=2)
            return
        try:
            yield from iter_records(url, keep, expected, None, require)
        except ShardError as exc:  # intact bytes that are not a shard of this kind: keep what was read
            warnings.warn(f"{exc} (skipped the rest of this shard)", stacklevel=2)

    def _online_samples(self) -> Iterator[dict]:
        cfg = self.cfg
        refs = (
            (ep, t)
            for ep in (decode_episode(k, parts, cfg.views, shard=url) for url, k, parts in self._records())
            for t in cfg.spec.decision_steps(ep.length)
        )
        aug_rng = self._rng(2)
        for ep, t in buffer_shuffle(refs, cfg.shuffle_buffer, self._rng(1)):
            video = torch.from_numpy(clip_video(ep, t, cfg.spec, cfg.views))
            if cfg.augment:
                video = augment_clip(video, aug_rng)
            yield low_dim_sample(ep, t, cfg.spec, cfg.seed) | {K.VIDEO: video}

    def _cached_samples(self) -> Iterator[dict]:
        cfg = self.cfg
        codec = lc.latent_codec(cfg.latent_codec)
        stride = cfg.spec.decision_stride
        records = ((url, k, json.loads(p[META]), p) for url, k, p in self._records())
        records = (r for r in records if r[2]["t"] % stride == 0)
        for url, key, meta, parts in buffer_shuffle(records, cfg.shuffle_buffer, self._rng(1)):
            try:
                sample = {
                    K.SAMPLE_ID: meta["sample_id"],
                    K.INSTRUCTION: choose_instruction(meta["instructions"], cfg.seed, meta["sample_id"]),
                    K.STATE: npy_load(parts[lc.STATE_MEMBER]),
                    K.CONTEXT_LATENTS: codec.decode(parts[lc.CONTEXT], meta["scales"]["context"]),
                    K.TARGET_LATENTS: codec.decode(parts[lc.TARGET], meta["scales"]["target"]),
                }
                if cfg.spec.chunk:
                    sample[K.ACTIONS] = npy_load(parts[lc.ACTIONS_MEMBER])[: cfg.spec.chunk]
                    sample[K.ACTION_MASK] = npy_load(parts[lc.MASK_MEMBER])[: cfg.spec.chunk]
            except (KeyError, ValueError) as exc:
                raise ShardError(f"shard {url}: record {key!r}: {type(exc).__name__}: {exc}") from exc
            yield sample

    def collate(self, samples: list[dict]) -> dict:
        """Stack, normalize state/actions, and pad text tokens to the longest prompt of the batch."""
        cfg = self.cfg
        batch: dict = {
            K.SAMPLE_ID: [s[K.SAMPLE_ID] for s in samples],
            K.INSTRUCTION: [s[K.INSTRUCTION] for s in samples],
        }
        state = torch.from_numpy(np.stack([s[K.STATE] for s in samples]))
        batch[K.STATE] = cfg.normalizer.normalize_state(state).float()
        if cfg.spec.chunk:
            actions = torch.from_numpy(np.stack([s[K.ACTIONS] for s in samples]))
            batch[K.ACTIONS] = cfg.normalizer.normalize_actions(actions).float()
            batch[K.ACTION_MASK] = torch.from_numpy(np.stack([s[K.ACTION_MASK] for s in samples])).bool()
        for key in (K.VIDEO, K.CONTEXT_LATENTS, K.TARGET_LATENTS):
            if key in samples[0]:
                batch[key] = torch.stack([s[key] for s in samples])
        tokens = [cfg.text.lookup(p) for p in batch[K.INSTRUCTION]]
        length = max(t.shape[0] for t in tokens)
        batch[K.TEXT_TOKENS] = torch.zeros(len(tokens), length, cfg.text.dim)
        batch[K.TEXT_MASK] = torch.zeros(len(tokens), length, dtype=torch.bool)
        for i, t in enumerate(tokens):
            batch[K.TEXT_TOKENS][i, : t.shape[0]] = t.float()
            batch[K.TEXT_MASK][i, : t.shape[0]] = True
        return batch

    def __iter__(self) -> Iterator[dict]:
        self._local_iter += 1
        cfg = self.cfg
        samples = {"online": self._online_samples, "cached": self._cached_samples}[cfg.mode]()
        batches = wds.batched(cfg.batch_size, collation_fn=self.collate, partial=cfg.nbatches is None)(samples)
        if cfg.nbatches is not None:
            batches = itertools.islice(batches, cfg.nbatches)
        yield from batches


def _zero() -> int:
    return 0


# The start of Lightning's mid-epoch resume warning (lightning.pytorch.loops.training_epoch_loop).
LIGHTNING_NOT_RESUMABLE = "You're resuming from a checkpoint that ended before the epoch ended and your dataloader is"


class EpochLoader(DataLoader):
    """DataLoader (batch_size=None: the stream batches) that advances the stream's epoch on every pass.

    ``resume(epoch, batches)`` makes the next pass replay epoch ``epoch`` from its batch ``batches``: the
    stream is deterministic for (seed, epoch), so skipping the consumed batches restores the data position.
    """

    _resume_skip = 0

    def resume(self, epoch: int, batches: int) -> None:
        self.dataset.epoch = epoch - 1
        self._resume_skip = batches
        # Lightning warns that "your dataloader is not resumable" when a run resumes mid-epoch from a loader without
        # state_dict/load_state_dict.  This loader is resumed here, from the datamodule's checkpointed position,
        # which is the trainer's count of processed batches: a loader's own count would be a batch ahead, since
        # Lightning prefetches one batch of a stream of unknown length.  The warning does not apply: drop it, only it.
        warnings.filterwarnings("ignore", message=LIGHTNING_NOT_RESUMABLE, category=UserWarning)

    def __iter__(self):
        self.dataset.epoch += 1
        skip, self._resume_skip = self._resume_skip, 0
        iterator = super().__iter__()
        for _ in range(skip):
            next(iterator, None)
        return iterator


def shard_list(root: Path, manifest: dict, count_key: str) -> list[tuple[str, int, str]]:
    """(path, record count, sha256) of every shard a manifest lists."""
    return [(str(root / s["path"]), int(s[count_key]), s["sha256"]) for s in manifest["shards"]]
