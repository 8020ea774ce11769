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

The model's settings (:class:`~vjepa_wam.models.config.WAMConfig`: the encoder identity, the text encoder, the views
and the chunk among them) are one object, ``wam``: under ``vjepa-wam`` it is linked from ``model.init_args.wam``
(``vjepa_wam/cli.py``), so the data section never declares them itself, and the stage module checks at setup that it
holds the same object.  ``setup`` checks the dataset itself before any step: the manifest first
(saying what to run when it is missing), then the views, stats and prompt embeddings, and derives the gradient
accumulation of ``global_batch_size``.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import json
import math
import os
import re
from functools import cached_property
from pathlib import Path

import lightning as L
from lightning.pytorch.utilities import rank_zero_info

from vjepa_wam.core.io import read_json
from vjepa_wam.core import constants as K
from vjepa_wam.data import latent_cache as lc
from vjepa_wam.data.normalization import MODES as NORMALIZATION_MODES
from vjepa_wam.data.normalization import Normalizer
from vjepa_wam.data.samples import CLIP_OFFSETS_LIBERO, SampleSpec
from vjepa_wam.data.shards import load_manifest
from vjepa_wam.data.streams import EpochLoader, KeepAll, SampleStream, SplitFilter, StreamConfig, shard_list
from vjepa_wam.models.config import WAMConfig, as_wam_config
from vjepa_wam.core.settings import COUNT, FLAG, POSITIVE_INT, SEED, Free, OneOf, Range, check_settings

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
        wam: the model's settings, linked from ``model.init_args.wam``; this reads its encoder identity (cached
            mode: selects and checks the latent cache, whose identity is compared by the weights' content hash), text
            encoder (selects ``<root>/text/<name>``), views (model order, each must be stored) and chunk (ignored
            without actions).  None: the :class:`WAMConfig` defaults.
        precision: latent cache precision (``bf16``, ``fp16`` or ``fp8``).
        clip_offsets: frame offsets of a clip relative to the decision step.
        context_frames: observed leading clip frames (2 = one context tubelet).
        batch_size: samples per batch and device.
        global_batch_size: samples per optimizer step over all devices (paper: LIBERO 128, GR1 256, real 64,
            DROID 192); the trainer accumulates ``global_batch_size / (world size x batch_size)`` batches, and a
            value that is no multiple of world size x batch_size is refused at setup.  None: no accumulation.
        num_workers: dataloader workers per rank.
        shuffle_buffer: samples held in the shuffle buffer (0: stream order).
        seed: seeds shard sampling, shuffling, instruction choice and augmentation (None: the run's
            ``seed_everything``).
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

    #: declared ranges of the arguments (``vjepa_wam.core.settings``), checked before anything is read
    SETTINGS = {
        "root": Free("a directory: its manifest.json is checked at setup, naming the converter to run"),
        "latents": OneOf(LATENT_MODES),
        "wam": Free("follows model.init_args.wam, whose own ranges are checked by the model"),
        "precision": OneOf(tuple(lc.PRECISIONS)),
        "clip_offsets": Free("frame offsets: checked as a whole (even count, increasing, holding 0)"),
        "context_frames": POSITIVE_INT,
        "batch_size": POSITIVE_INT,
        "global_batch_size": Range(lo=1, integer=True, optional=True, why="null: no accumulation"),
        "num_workers": COUNT,
        "shuffle_buffer": Range(lo=0, integer=True, why="0: stream order"),
        "seed": SEED,
        "samples_per_epoch": Range(lo=1, integer=True, optional=True, why="null: finite epochs"),
        "val_fraction": Range(lo=0, hi=1, hi_open=True, why="a fraction of the episodes"),
        "val_root": Free("a dataset root, checked as data.init_args.root is"),
        "decision_stride": POSITIVE_INT,
        "action_stride": POSITIVE_INT,
        "normalization": OneOf(tuple(NORMALIZATION_MODES)),
        "augment": FLAG,
        "skip_corrupt_shards": FLAG,
        "with_actions": FLAG,
    }

    def __init__(
        self,
        root: str,
        latents: str = "cached",
        wam: WAMConfig | None = None,
        precision: str = "bf16",
        clip_offsets: tuple[int, ...] = CLIP_OFFSETS_LIBERO,
        context_frames: int = 2,
        batch_size: int = 16,
        global_batch_size: int | None = None,
        num_workers: int = 4,
        shuffle_buffer: int = 256,
        seed: int | None = None,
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
        check_settings("data.init_args", type(self), locals())
        super().__init__()
        if augment and latents == "cached":
            raise ValueError("augment=True needs latents='online': augmented clips cannot be cached")
        self.root = expand_root(root)
        self.val_root = expand_root(val_root) if val_root else None
        self.wam = as_wam_config(wam, "data.init_args.wam")
        self.latents, self.precision = latents, precision
        self.spec = SampleSpec(
            tuple(clip_offsets), context_frames, chunk=self.wam.chunk if with_actions else 0,
            decision_stride=decision_stride, action_stride=action_stride,
        )
        self.batch_size, self.global_batch_size = batch_size, global_batch_size
        self.num_workers, self.shuffle_buffer, self.seed = num_workers, shuffle_buffer, K.run_seed(seed)
        self.batch_plan: dict | None = None
        self.samples_per_epoch, self.val_fraction = samples_per_epoch, val_fraction
        self.normalization, self.augment, self.skip_corrupt_shards = normalization, augment, skip_corrupt_shards
        self.with_actions = with_actions

    # -- the model's facts this reads (one object: ``wam``) ---------------------------------------------
    @property
    def encoder(self) -> str:
        return self.wam.encoder

    @property
    def encoder_weights(self) -> str | None:
        return self.wam.encoder_weights

    @property
    def image_size(self) -> int | None:
        return self.wam.image_size

    @property
    def text_encoder(self) -> str:
        return self.wam.text_encoder

    # -- dataset facts (lazy: read on first use, also by LightningCLI links) -------------------------
    @cached_property
    def manifest(self) -> dict:
        return dataset_manifest(self.root, "data.init_args.root")

    @cached_property
    def stats(self) -> dict:
        path = self.root / "stats.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: run `vjepa-wam-prep stats --root {self.root}`")
        return read_json(path)

    @cached_property
    def normalizer(self) -> Normalizer:
        return Normalizer(self.stats, self.normalization)

    @cached_property
    def views(self) -> list[str]:
        stored = list(self.manifest["views"])
        views = list(self.wam.views)
        missing = [v for v in views if v not in stored]
        if missing:
            raise ValueError(f"model.init_args.wam.views {views}: views {missing} not stored in {self.root} (stored "
                             f"views: {stored}): set --model.init_args.wam.views to stored names, in model order")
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

    # -- setup-time checks ------------------------------------------------------------------------
    def setup(self, stage: str | None = None) -> None:
        """Check the dataset (manifest first, then views, stats and prompt embeddings) and plan the global batch."""
        _ = self.manifest, self.views, self.normalizer, self.text_cache
        if self.val_root is not None:
            dataset_manifest(self.val_root, "data.init_args.val_root")
        trainer = getattr(self, "trainer", None)
        if trainer is not None and stage in (None, "fit"):
            self.batch_plan = plan_global_batch(self.global_batch_size, self.batch_size, trainer)

    # -- latent cache ----------------------------------------------------------------------------
    def expected_encoder_identity(self) -> dict:
        from vjepa_wam.encoders.registry import weights_identity

        contract = self.wam.encoder_contract()
        try:
            digest = weights_identity(self.encoder, self.encoder_weights)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"model.init_args.wam.encoder_weights: {err}") from err
        return {"name": self.encoder, "weights": self.encoder_weights, "weights_sha256": digest, "key": contract.key()}

    def latent_directory(self, root: Path | None = None) -> Path:
        """The cache this datamodule reads, after checking encoder identity and sample geometry."""
        root = root or self.root
        expected = self.expected_encoder_identity()
        directory = lc.latent_dir(root, self.encoder, expected["key"], self.precision)
        if not (directory / "manifest.json").is_file():
            others = sorted(p.parent for p in (root / "latents").glob(f"*-{self.precision}/manifest.json"))
            found = {p.name: lc.load_latent_manifest(p)["encoder"]["name"] for p in others}
            build = f"`vjepa-wam-prep latents --root {root} --config <this run's config>`"
            if found:
                size = "" if self.image_size is None else f" at image_size {self.image_size}"
                raise ValueError(
                    f"model.init_args.wam.encoder {self.encoder!r}{size}: no latent cache at "
                    f"{directory}; caches found were built by {found}: set --model.init_args.wam.encoder to a cached "
                    f"encoder, or build this one with {build}"
                )
            raise FileNotFoundError(f"{directory} not found: build the latent cache with {build}")
        manifest = lc.load_latent_manifest(directory)
        lc.check_encoder_identity(manifest, directory, expected)
        self._check_geometry(manifest, directory)
        return directory

    def _check_geometry(self, manifest: dict, directory: Path) -> None:
        """One line per sample-geometry field the cache cannot serve, each naming the config field and the fix."""
        cached, spec = manifest["spec"], self.spec
        rebuild = f"rebuild it with `vjepa-wam-prep latents --root {self.root} --config <this run's config> ..."
        problems = []
        if list(cached["clip_offsets"]) != list(spec.clip_offsets) or cached["context_frames"] != spec.context_frames:
            problems.append(
                f"data.init_args.clip_offsets/context_frames {list(spec.clip_offsets)}/{spec.context_frames}: the "
                f"cache holds {cached['clip_offsets']}/{cached['context_frames']}; set those, or {rebuild} "
                "--clip-offsets`"
            )
        if spec.decision_stride % cached["decision_stride"]:
            problems.append(
                f"data.init_args.decision_stride {spec.decision_stride} is not a multiple of the cached "
                f"{cached['decision_stride']}: set a multiple, or {rebuild} --stride`"
            )
        if spec.chunk > cached["chunk"]:
            problems.append(
                f"model.init_args.wam.chunk {spec.chunk} is longer than the cached chunk {cached['chunk']}: set "
                f"--model.init_args.wam.chunk {cached['chunk']}, or {rebuild}`"
            )
        if spec.chunk and spec.action_stride != cached["action_stride"]:
            problems.append(
                f"data.init_args.action_stride {spec.action_stride}: the cache holds {cached['action_stride']}; set "
                f"that, or {rebuild} --action-stride {spec.action_stride}`"
            )
        if manifest["views"] != self.views:
            problems.append(
                f"model.init_args.wam.views {self.views}: the cache holds the views in the order "
                f"{manifest['views']}; set --model.init_args.wam.views {json.dumps(manifest['views'])}, or {rebuild}`"
            )
        if problems:
            raise ValueError("\n".join(f"latent cache {directory}: {p}" for p in problems))  # one line each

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


def dataset_manifest(root: Path, field: str) -> dict:
    """The episode manifest of a dataset root; a missing one says which field to fix and what to run."""
    if not (root / "manifest.json").is_file():
        where = "does not exist" if not root.exists() else "holds no manifest.json"
        raise FileNotFoundError(
            f"{field} {root} {where}: convert a dataset into it first (`vjepa-wam-prep libero-hdf5 --src DIR --out "
            f"{root}` or `vjepa-wam-prep lerobot --src DIR --out {root}`), then `vjepa-wam-prep stats --root {root}` "
            f"and `vjepa-wam-prep text --root {root}`, or point {field} at a converted dataset"
        )
    return load_manifest(root)


def plan_global_batch(global_batch_size: int | None, batch_size: int, trainer) -> dict:
    """Set ``trainer.accumulate_grad_batches`` so that world size x batch_size x accumulation = the global batch."""
    world = int(trainer.world_size)
    per_step = world * batch_size
    configured = int(trainer.accumulate_grad_batches)
    if global_batch_size is None:
        plan = {"global_batch_size": per_step * configured, "accumulate_grad_batches": configured}
    else:
        fits = [b for b in range(1, global_batch_size // world + 1) if global_batch_size % (world * b) == 0]
        if global_batch_size % per_step:
            hint = f"a batch_size in {fits}" if fits else f"a device count that divides {global_batch_size}"
            raise ValueError(
                f"data.init_args.global_batch_size {global_batch_size} cannot be met with {world} device(s) x "
                f"data.init_args.batch_size {batch_size} = {per_step} samples per step: choose {hint}"
            )
        accumulate = global_batch_size // per_step
        if configured not in (1, accumulate):
            raise ValueError(
                f"trainer.accumulate_grad_batches {configured} contradicts data.init_args.global_batch_size "
                f"{global_batch_size} ({world} x {batch_size} x {accumulate}): drop trainer.accumulate_grad_batches"
            )
        trainer.accumulate_grad_batches = accumulate
        plan = {"global_batch_size": global_batch_size, "accumulate_grad_batches": accumulate}
    plan |= {"world_size": world, "batch_size": batch_size}
    plan["message"] = (f"global batch {plan['global_batch_size']} = {world} device(s) x {batch_size} per device x "
                       f"{plan['accumulate_grad_batches']} accumulated batch(es)")
    rank_zero_info(plan["message"])
    return plan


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
