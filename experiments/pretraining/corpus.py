"""The encoder-pretraining corpus (``experiments.video_corpus``): reading, random clips, captions, the probe split.

``load_split(root, "corpus" | "probe")`` checks every shard against the manifest's sha256 and returns its episodes
(frames and meta).  :class:`ClipStream` draws endless random clips (``clip_frames`` stored frames, ``clip_stride``
apart) from the corpus episodes, seeded, with the caption of each clip when asked; :class:`VideoCorpusDataModule`
serves them to ``vjepa-wam fit`` (the encoder-pretraining stage, ``experiments.pretraining.module.EncoderPretraining``).

A caption says where the gripper goes during the clip and what the scene holds, from the simulator's positions
(never seen by the encoder): ``"the gripper moves left and down, ending over the blue cube. on the table: blue,
green and red cubes."``.  Image directions: +y is right in the front view, +x towards the camera.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset

from vjepa_wam.core.io import read_json
from vjepa_wam.data.shards import iter_records, npy_load, sha256_file
from vjepa_wam.core.settings import COUNT, FLAG, POSITIVE_INT, SEED, Free, check_settings

CORPUS_FORMAT = "vjepa_wam.video_corpus/1"
SPLITS = ("corpus", "probe", "probe_varied")
MOVE_M, NEAR_M = 0.03, 0.08  # a displacement worth a word; the object the gripper ends over


@dataclass
class CorpusEpisode:
    """One stored episode: frames (F, H, W, 3) uint8 and its meta (``experiments.video_corpus``)."""

    frames_FHWC: np.ndarray
    meta: dict[str, Any]


def load_split(root: str | Path, split: str) -> list[CorpusEpisode]:
    """Every episode of ``split`` (one of :data:`SPLITS`), each shard checked against the manifest's sha256."""
    root = Path(root)
    path = root / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: write it with python -m experiments.video_corpus --out {root}")
    manifest = read_json(path)
    if not isinstance(manifest, dict) or manifest.get("format") != CORPUS_FORMAT:
        raise ValueError(
            f"{root}/manifest.json: format {manifest.get('format')!r}, expected {CORPUS_FORMAT!r} "
            "(written by python -m experiments.video_corpus)"
        )
    if split not in SPLITS:
        raise ValueError(f"corpus split {split!r}: expected one of {SPLITS}")
    episodes = []
    for shard in manifest[split]:
        path = root / shard["file"]
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: listed in {root}/manifest.json but missing; rerun python -m experiments.video_corpus"
            )
        if sha256_file(path) != shard["sha256"]:
            raise ValueError(
                f"{path}: sha256 differs from {root}/manifest.json (a modified or partial shard); "
                "delete it and rerun experiments.video_corpus"
            )
        for _, parts in iter_records(path, expected=shard["episodes"]):
            episodes.append(CorpusEpisode(npy_load(parts["frames.npy"]), json.loads(parts["meta.json"])))
    return episodes


def _series(words: list[str]) -> str:
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def caption(meta: dict[str, Any], first: int, last: int) -> str:
    """What happens between stored frames ``first`` and ``last`` of a corpus episode, in words."""
    start, end = np.asarray(meta["eef"][first]), np.asarray(meta["eef"][last])
    dx, dy, dz = end - start
    moves = [
        word
        for value, word in (
            (dy, "right"),
            (-dy, "left"),
            (dx, "towards the camera"),
            (-dx, "away from the camera"),
            (dz, "up"),
            (-dz, "down"),
        )
        if value > MOVE_M
    ]
    motion = "moves " + _series(moves) if moves else "stays in place"
    objects = np.asarray(meta["objects"][last])[:, :2]
    distances = np.linalg.norm(objects - end[:2], axis=1)
    nearest = int(np.argmin(distances))
    where = f"over the {meta['colours'][nearest]} cube" if distances[nearest] < NEAR_M else "over the table"
    return f"the gripper {motion}, ending {where}. on the table: {_series(sorted(meta['colours']))} cubes."


class ClipStream(IterableDataset):
    """Endless random clips of the corpus: ``{"video": (T, C, H, W) uint8[, "caption": str]}``.

    Args:
        episodes: corpus episodes (:func:`load_split`).
        clip_frames: frames per clip.
        clip_stride: stored frames between consecutive clip frames (2: the demo's 4 env steps).
        captions: add each clip's caption.
        seed: seeds the draws (each dataloader worker adds its id).
    """

    def __init__(
        self, episodes: list[CorpusEpisode], clip_frames: int, clip_stride: int, captions: bool = False, seed: int = 0
    ) -> None:
        span = (clip_frames - 1) * clip_stride + 1
        short = [i for i, e in enumerate(episodes) if len(e.frames_FHWC) < span]
        if short:
            raise ValueError(
                f"corpus episodes {short[:5]} have fewer than the {span} frames a clip of {clip_frames} "
                f"frames {clip_stride} apart spans"
            )
        self.episodes, self.clip_frames, self.clip_stride = episodes, clip_frames, clip_stride
        self.captions, self.seed, self.span = captions, seed, span
        self.start_step = 0  # a resumed run draws other clips than the first run's

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker = torch.utils.data.get_worker_info()
        rng = np.random.default_rng((self.seed, self.start_step, worker.id if worker else 0))
        while True:
            episode = self.episodes[int(rng.integers(len(self.episodes)))]
            first = int(rng.integers(len(episode.frames_FHWC) - self.span + 1))
            frames = episode.frames_FHWC[first : first + self.span : self.clip_stride]
            item: dict[str, Any] = {"video": torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)}
            if self.captions:
                item["caption"] = caption(episode.meta, first, first + self.span - 1)
            yield item


class VideoCorpusDataModule(L.LightningDataModule):
    """Random corpus clips for encoder pretraining (an endless stream: bound the run with ``trainer.max_steps``).

    Args:
        root: the corpus folder (``experiments.video_corpus --out``).
        clip_frames: frames per clip (a multiple of 2 for video encoders; the VAE's ``1 + 2k``).
        clip_stride: stored frames between clip frames.
        batch_size: clips per batch.
        captions: add captions (the video-text objective).
        seed: seeds the clip draws.
        num_workers: dataloader workers (0: in the training process).
    """

    SETTINGS = {
        "root": Free("the corpus folder: its split file is read at setup"), "clip_frames": POSITIVE_INT,
        "clip_stride": POSITIVE_INT, "batch_size": POSITIVE_INT, "captions": FLAG, "seed": SEED, "num_workers": COUNT,
    }

    def __init__(
        self,
        root: str = "results/pretrain/corpus",
        clip_frames: int = 8,
        clip_stride: int = 2,
        batch_size: int = 32,
        captions: bool = False,
        seed: int = 0,
        num_workers: int = 0,
    ) -> None:
        check_settings("data.init_args", type(self), locals())
        super().__init__()
        self.root, self.clip_frames, self.clip_stride = root, clip_frames, clip_stride
        self.batch_size, self.captions, self.seed, self.num_workers = batch_size, captions, seed, num_workers
        self.stream: ClipStream | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.stream is None:
            self.stream = ClipStream(
                load_split(self.root, "corpus"), self.clip_frames, self.clip_stride, self.captions, self.seed
            )

    def train_dataloader(self) -> DataLoader:
        assert self.stream is not None, "setup() first"
        self.stream.start_step = self.trainer.global_step if self.trainer is not None else 0
        return DataLoader(self.stream, batch_size=self.batch_size, num_workers=self.num_workers)
