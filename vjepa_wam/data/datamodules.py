"""LightningDataModules for predictor pretraining and joint world-action training.

Both read the shards written by ``vjepa-wam-prep`` under one dataset root::

    <root>/manifest.json  shards/episodes-*.tar     episodes (vjepa-wam-prep libero-hdf5 | lerobot)
    <root>/stats.json                               action / state statistics (vjepa-wam-prep stats)
    <root>/text/<text encoder>/                     prompt embeddings (vjepa-wam-prep text)
    <root>/latents/<encoder>-<contract>-<precision>/  cached latents (vjepa-wam-prep latents)

``latents: cached`` yields CONTEXT_LATENTS / TARGET_LATENTS read from the latent cache (which must have
been built by the configured encoder: a mismatch raises naming both); ``latents: online`` yields VIDEO
(uint8 clips) and the LightningModule runs the frozen encoder on its device.  Both modes yield the same
SAMPLE_ID, INSTRUCTION, TEXT_TOKENS / TEXT_MASK, STATE, ACTIONS / ACTION_MASK for the same samples.

``samples_per_epoch`` set: resampled shards and a fixed number of batches per rank (DDP-safe); unset: a
finite epoch in which every sample of the split is seen exactly once across ranks and workers (training: the
shards in a new seeded order each epoch).

Shape letters as in ``vjepa_wam/constants.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from functools import cached_property
from pathlib import Path

import lightning as L

from vjepa_wam.data import latent_cache as lc
from vjepa_wam.data.normalization import Normalizer
from vjepa_wam.data.samples import CLIP_OFFSETS_LIBERO, SampleSpec
from vjepa_wam.data.shards import load_manifest
from vjepa_wam.data.streams import EpochLoader, KeepAll, SampleStream, SplitFilter, StreamConfig, shard_list

LATENT_MODES = ("cached", "online")


def expand_root(root: str) -> Path:
    """Expand ``~`` and ``$VAR`` / ``${VAR}``; an unset variable raises naming it."""
    expanded = os.path.expanduser(os.path.expandvars(root))
    unset = re.findall(r"\$\{?(\w+)\}?", expanded)
    if unset:
        raise ValueError(f"data root {root!r}: environment variable(s) {unset} are not set")
    return Path(expanded)


class WAMDataModule(L.LightningDataModule):
    """Shards -> batches for one training stage (see the module docstring).

    Args:
        root: dataset root; may contain environment variables (``${VJEPA_WAM_DATA}/libero``).
        latents: ``cached`` (latent shards) or ``online`` (video; the module runs the frozen encoder).
        encoder: frozen visual encoder registry name (cached mode: selects and checks the latent cache).
        encoder_weights: the encoder weights path the model uses (checked against the cache identity).
        image_size: encoder input resolution override, as given to the model (None: the entry's default).
        precision: latent cache precision (``bf16``, ``fp16`` or ``fp8``).
        text_encoder: text encoder registry name (selects ``<root>/text/<name>``).
        clip_offsets: frame offsets of a clip relative to the decision step.
        context_frames: observed leading clip frames (2 = one context tubelet).
        chunk: action-chunk length (ignored without actions).
        views: camera views in model order (None: every stored view, in stored order).
        batch_size: samples per batch and rank.
        num_workers: dataloader workers per rank.
        shuffle_buffer: samples held in the shuffle buffer.
        seed: seeds shard sampling, shuffling, instruction choice and augmentation.
        samples_per_epoch: resampled epochs of this many samples (over all ranks); None: finite epochs.
        val_fraction: fraction of episodes (by a hash of the id) held out for validation.
        val_root: a separate validation dataset root (overrides ``val_fraction``).
        decision_stride: decision steps every this many frames (DROID at 5 Hz from 15 Hz: 3).
        action_stride: frames between consecutive chunk steps.
        normalization: ``quantile`` (LIBERO) or ``minmax`` (GR-1).
        augment: one crop (95-100% area) + rotation (+/-3 deg) per clip (online mode, training only).
        skip_corrupt_shards: warn and skip shards that fail their manifest sha256 or cannot be read (each is verified
            before its first record is read), instead of raising naming the shard.
        with_actions: yield ACTIONS / ACTION_MASK (joint training) or not (pretraining).
    """

    def __init__(
        self,
        root: str,
        latents: str = "cached",
        encoder: str = "vjepa2_1_vitl16",
        encoder_weights: str | None = None,
        image_size: int | None = None,
        precision: str = "bf16",
        text_encoder: str = "t5_v1_1_xxl",
        clip_offsets: tuple[int, ...] = CLIP_OFFSETS_LIBERO,
        context_frames: int = 2,
        chunk: int = 32,
        views: list[str] | None = None,
        batch_size: int = 16,
        num_workers: int = 4,
        shuffle_buffer: int = 256,
        seed: int = 7,
        samples_per_epoch: int | None = None,
        val_fraction: float = 0.0,
        val_root: str | None = None,
        decision_stride: int = 1,
        action_stride: int = 1,
        normalization: str = "quantile",
        augment: bool = False,
        skip_corrupt_shards: bool = False,
        with_actions: bool = True,
    ) -> None:
        super().__init__()
        if latents not in LATENT_MODES:
            raise ValueError(f"latents must be one of {LATENT_MODES}, got {latents!r}")
        if augment and latents == "cached":
            raise ValueError("augment=True needs latents='online': augmented clips cannot be cached")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.root = expand_root(root)
        self.val_root = expand_root(val_root) if val_root else None
        self.latents, self.encoder, self.encoder_weights, self.image_size = (
            latents,
            encoder,
            encoder_weights,
            image_size,
        )
        self.precision, self.text_encoder = precision, text_encoder
        self.spec = SampleSpec(
            tuple(clip_offsets), context_frames, chunk if with_actions else 0, decision_stride, action_stride
        )
        self._views = list(views) if views else None
        self.batch_size, self.num_workers, self.shuffle_buffer, self.seed = (
            batch_size,
            num_workers,
            shuffle_buffer,
            seed,
        )
        self.samples_per_epoch, self.val_fraction = samples_per_epoch, val_fraction
        self.normalization, self.augment, self.skip_corrupt_shards = normalization, augment, skip_corrupt_shards
        self.with_actions = with_actions

    # -- dataset facts (lazy: read on first use, also by LightningCLI links) -------------------------
    @cached_property
    def manifest(self) -> dict:
        return load_manifest(self.root)

    @cached_property
    def stats(self) -> dict:
        path = self.root / "stats.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: run `vjepa-wam-prep stats --root {self.root}`")
        return json.loads(path.read_text())

    @cached_property
    def normalizer(self) -> Normalizer:
        return Normalizer(self.stats, self.normalization)

    @cached_property
    def views(self) -> list[str]:
        stored = list(self.manifest["views"])
        views = self._views or stored
        missing = [v for v in views if v not in stored]
        if missing:
            raise ValueError(f"{self.root}: views {missing} not stored (stored views: {stored})")
        return views

    @cached_property
    def text_cache(self) -> lc.TextTokenCache:
        cache = lc.TextTokenCache(lc.text_dir(self.root, self.text_encoder))
        if cache.identity.get("name") != self.text_encoder:
            raise ValueError(
                f"text cache {cache.directory} holds {cache.identity}, expected text encoder {self.text_encoder!r}"
            )
        return cache

    @property
    def text_dim(self) -> int:
        return self.text_cache.dim

    @property
    def state_dim(self) -> int:
        return int(self.manifest["keys"]["state"]["shape"][-1])

    @property
    def action_dim(self) -> int:
        return int(self.manifest["keys"]["actions"]["shape"][-1])

    # -- latent cache ----------------------------------------------------------------------------
    def expected_encoder_identity(self) -> dict:
        from vjepa_wam.encoders.registry import encoder_entry

        contract = encoder_entry(self.encoder).contract
        if self.image_size is not None:
            contract = dataclasses.replace(contract, resolution=int(self.image_size))
        return {"name": self.encoder, "weights": self.encoder_weights, "key": contract.key()}

    def latent_directory(self, root: Path | None = None) -> Path:
        """The cache this datamodule reads, after checking encoder identity and sample geometry."""
        root = root or self.root
        expected = self.expected_encoder_identity()
        directory = lc.latent_dir(root, self.encoder, expected["key"], self.precision)
        if not (directory / "manifest.json").is_file():
            others = sorted(p.parent for p in (root / "latents").glob(f"*-{self.precision}/manifest.json"))
            found = {str(p): lc.load_latent_manifest(p)["encoder"] for p in others}
            if found:
                raise ValueError(
                    f"no latent cache for encoder {expected} at {directory}; caches found were built by {found}"
                )
            raise FileNotFoundError(
                f"{directory} not found: run `vjepa-wam-prep latents --root {root} --encoder {self.encoder}`"
            )
        manifest = lc.load_latent_manifest(directory)
        lc.check_encoder_identity(manifest, directory, expected)
        self._check_geometry(manifest, directory)
        return directory

    def _check_geometry(self, manifest: dict, directory: Path) -> None:
        cached = manifest["spec"]
        problems = []
        if (
            tuple(cached["clip_offsets"]) != self.spec.clip_offsets
            or cached["context_frames"] != self.spec.context_frames
        ):
            problems.append(
                f"clip offsets/context {cached['clip_offsets']}/{cached['context_frames']} vs "
                f"{list(self.spec.clip_offsets)}/{self.spec.context_frames}"
            )
        if self.spec.decision_stride % cached["decision_stride"]:
            problems.append(
                f"decision_stride {self.spec.decision_stride} is not a multiple of the cached "
                f"{cached['decision_stride']}"
            )
        if self.spec.chunk > cached["chunk"] or self.spec.action_stride != cached["action_stride"]:
            problems.append(
                f"chunk/action_stride {self.spec.chunk}/{self.spec.action_stride} vs cached "
                f"{cached['chunk']}/{cached['action_stride']}"
            )
        if manifest["views"] != self.views:
            problems.append(f"views {manifest['views']} vs {self.views}")
        if problems:
            raise ValueError(f"latent cache {directory} does not match the datamodule: " + "; ".join(problems))

    # -- streams -----------------------------------------------------------------------------------
    def _rank_world(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            return int(trainer.global_rank), int(trainer.world_size)
        return 0, 1

    def stream(self, split: str = "train", rank: int | None = None, world_size: int | None = None) -> SampleStream:
        """The :class:`SampleStream` of ``split`` ('train' or 'val') for one rank."""
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        r, w = self._rank_world()
        rank, world_size = (r if rank is None else rank), (w if world_size is None else world_size)
        train = split == "train"
        root = self.val_root if (not train and self.val_root) else self.root
        keep = (
            KeepAll()
            if (self.val_root and not train) or self.val_fraction == 0
            else SplitFilter(self.val_fraction, not train)
        )
        if self.latents == "cached":
            directory = self.latent_directory(root)
            shards = shard_list(directory, lc.load_latent_manifest(directory), "samples")
        else:
            shards = shard_list(root, load_manifest(root) if root != self.root else self.manifest, "episodes")
        nbatches = None
        if train and self.samples_per_epoch:
            nbatches = math.ceil(self.samples_per_epoch / (world_size * self.batch_size * max(1, self.num_workers)))
        cfg = StreamConfig(
            shards=shards,
            mode=self.latents,
            spec=self.spec,
            views=self.views,
            normalizer=self.normalizer,
            text=self.text_cache,
            batch_size=self.batch_size,
            seed=self.seed,
            shuffle_buffer=self.shuffle_buffer if train else 0,
            nbatches=nbatches,
            rank=rank,
            world_size=world_size,
            keep_episode=keep,
            augment=self.augment and train,
            skip_corrupt=self.skip_corrupt_shards,
            latent_codec=self.precision,
            workers=self.num_workers,
            shard_shuffle=train,
        )
        return SampleStream(cfg)

    def dataloader(self, split: str = "train", rank: int | None = None, world_size: int | None = None) -> EpochLoader:
        workers = self.num_workers
        return EpochLoader(
            self.stream(split, rank, world_size),
            batch_size=None,
            num_workers=workers,
            persistent_workers=False,
            pin_memory=False,
        )

    def train_dataloader(self) -> EpochLoader:
        self._train_loader = self.dataloader("train")
        resume = getattr(self, "_resume_position", None)
        if resume is not None:
            self._train_loader.resume(resume["epoch"], resume["batches"])
            self._resume_position = None
        return self._train_loader

    # -- data position in checkpoints (exact resume) ---------------------------------------------------
    def state_dict(self) -> dict:
        loader = getattr(self, "_train_loader", None)
        trainer = getattr(self, "trainer", None)
        if loader is None or trainer is None:
            return {}
        batches = int(trainer.fit_loop.epoch_loop.batch_progress.current.processed)
        return {"epoch": int(loader.dataset.epoch), "batches": batches, "seed": self.seed}

    def load_state_dict(self, state_dict: dict) -> None:
        if state_dict:
            self._resume_position = {"epoch": int(state_dict["epoch"]), "batches": int(state_dict["batches"])}

    def val_dataloader(self):
        if self.val_root is None and self.val_fraction == 0:
            return []
        return self.dataloader("val")


class JointDataModule(WAMDataModule):
    """Joint world-action training: video/latents + text + state + action chunks (see :class:`WAMDataModule`)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("with_actions", True)
        super().__init__(*args, **kwargs)


class PretrainDataModule(WAMDataModule):
    """Predictor pretraining: video/latents + text + state, no actions (see :class:`WAMDataModule`)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs["with_actions"] = False
        super().__init__(*args, **kwargs)
