"""``vjepa-wam-prep``: dataset conversion, statistics, text embeddings and latent caching.

Subcommands, in the order a dataset goes through them::

    vjepa-wam-prep libero-hdf5 --src DIR --out ROOT        # or: lerobot --src DIR --out ROOT --preset libero
    vjepa-wam-prep stats --root ROOT
    vjepa-wam-prep text --root ROOT --text-encoder t5_v1_1_xxl --path /models/t5-v1_1-xxl
    vjepa-wam-prep latents --root ROOT --config configs/libero.yaml   # the model config's encoder, size, chunk
    torchrun --nproc_per_node 8 --no-python vjepa-wam-prep latents ...   # or srun: the ranks share the shards
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from vjepa_wam.data.samples import CLIP_OFFSETS_LIBERO, SampleSpec


def _convert(source, args: argparse.Namespace) -> dict:
    """Writes ``source`` with the options of :func:`_add_conversion_args` and reports what was written."""
    from data_prep.shards import write_dataset

    m = write_dataset(
        source, args.out, shard_size=args.shard_size, skip_bad=args.skip_bad, codec=args.frame_codec,
        shuffle_seed=args.shuffle_seed,
    )
    print(
        f"wrote {m['episodes']} episodes ({m['frames']} frames, {len(m['skipped'])} skipped) "
        f"in {len(m['shards'])} shards to {args.out}"
    )
    return m


def _note_paper_set(manifest: dict) -> None:
    from data_prep.libero_hdf5 import paper_set_note

    note = paper_set_note(manifest)
    if note:
        print(note, file=sys.stderr)


def _libero_hdf5(args: argparse.Namespace) -> None:
    from data_prep.libero_hdf5 import LiberoHDF5Source

    source = LiberoHDF5Source(args.src, views=tuple(args.views), fps=args.fps, frame_alignment=args.frame_alignment)
    manifest = _convert(source, args)
    prompts = manifest["source"]["prompts"]
    print(f"prompts: {prompts['benchmark_files']} files from LIBERO's benchmark task.language, "
          f"{prompts['bddl_text_files']} from their problem_info (no benchmark task)")
    _note_paper_set(manifest)


def _lerobot(args: argparse.Namespace) -> None:
    from data_prep.lerobot import LeRobotSource

    source = LeRobotSource(
        args.src,
        preset=args.preset,
        image_keys=args.image_keys,
        state_key=args.state_key,
        action_key=args.action_key,
        view_names=args.view_names,
        fps_rtol=args.fps_rtol,
        fps=args.fps,
    )
    manifest = _convert(source, args)
    if args.preset == "libero":
        _note_paper_set(manifest)


def _stats(args: argparse.Namespace) -> None:
    from data_prep.stats import compute_stats

    s = compute_stats(args.root, skip_corrupt=args.skip_corrupt_shards)
    skipped = f" ({len(s['skipped_shards'])} corrupt shards skipped)" if s["skipped_shards"] else ""
    print(f"stats over {s['frames']} frames of {s['episodes']} episodes{skipped} -> {args.root}/stats.json")


def _text(args: argparse.Namespace) -> None:
    from data_prep.text import write_text_cache

    out = write_text_cache(args.root, args.text_encoder, path=args.path, batch_size=args.batch_size, device=args.device)
    print(f"prompt embeddings -> {out}")


def latents_model_config(configs: Sequence[str] | None, ckpt: str | None):
    """The :class:`~vjepa_wam.models.config.WAMConfig` the latents follow: the training config files' (merged, later
    wins) or the one a checkpoint records; exactly one of the two."""
    from vjepa_wam.core.checkpoint_file import CKPT_KEY, read_checkpoint
    from vjepa_wam.cli import wam_of_configs
    from vjepa_wam.models.config import WAMConfig

    if bool(configs) == bool(ckpt):
        raise ValueError("give the model config once: --config FILE (the training config, repeatable) or --ckpt PATH")
    if configs:
        return wam_of_configs(list(configs))
    return WAMConfig.from_dict(read_checkpoint(ckpt, "--ckpt")[CKPT_KEY].get("wam"), f"--ckpt {ckpt}: {CKPT_KEY}.wam")


def _latents(args: argparse.Namespace) -> None:
    import torch

    from data_prep.latents import write_latents

    wam = latents_model_config(args.config, args.ckpt)
    spec = SampleSpec(tuple(args.clip_offsets), args.context_frames, chunk=wam.chunk, decision_stride=args.stride,
                      action_stride=args.action_stride)
    out = write_latents(
        args.root,
        wam.encoder,
        weights=wam.encoder_weights,
        precision=args.precision,
        batch_size=args.batch_size,
        num_workers=args.num_workers,
        device=args.device,
        spec=spec,
        views=wam.views,
        image_size=wam.image_size,
        skip_corrupt=args.skip_corrupt_shards,
        wait_hours=args.wait_hours,
    )
    if torch.distributed.is_initialized() and torch.distributed.get_rank() != 0:
        return  # one of several ranks: rank 0 reports
    manifest = json.loads((out / "manifest.json").read_text())
    skipped = f" ({len(manifest['skipped_shards'])} corrupt shards skipped)" if manifest["skipped_shards"] else ""
    print(f"{manifest['samples']} samples{skipped}, {manifest['bytes_per_sample'] / 1e6:.3f} MB per sample -> {out}")


def _add_conversion_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output dataset root (shards/, manifest.json)")
    p.add_argument("--shard-size", type=int, default=16, help="episodes per tar shard (default: 16)")
    p.add_argument(
        "--shuffle-seed", type=int, default=None,
        help="put the episodes into shards in this seed's random order, so that every shard mixes tasks "
        "(default: the source's order)",
    )
    p.add_argument(
        "--skip-bad", action="store_true", help="report and skip bad episodes instead of stopping at the first"
    )
    p.add_argument(
        "--frame-codec",
        choices=("npy", "mp4"),
        default="npy",
        help="per-view frame storage: npy (raw uint8, lossless, default) or mp4 (H.264 CRF 18, lossy, several times "
        "smaller)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vjepa-wam-prep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_libero_hdf5, _add_lerobot, _add_stats, _add_text, _add_latents):
        add(sub)
    return parser


def _add_libero_hdf5(sub) -> None:
    p = sub.add_parser("libero-hdf5", help="convert LIBERO HDF5 demonstrations to episode shards")
    p.add_argument("--src", required=True, help="a LIBERO *.hdf5 file or a directory searched recursively")
    p.add_argument(
        "--views", nargs="+", default=["agentview_rgb", "eye_in_hand_rgb"], help="obs image keys, in model order"
    )
    p.add_argument("--fps", type=float, default=20.0, help="control rate in Hz (LIBERO: 20)")
    p.add_argument(
        "--frame-alignment", choices=("auto", "observation_after_action", "observation_before_action"), default="auto",
        help="how the files store each observation relative to its action; auto: measured per file from "
        "obs/joint_states and data/demo_i/states (LIBERO's own files: after, shifted by one step on conversion)",
    )
    _add_conversion_args(p)
    p.set_defaults(func=_libero_hdf5)


def _add_lerobot(sub) -> None:
    p = sub.add_parser("lerobot", help="convert a LeRobot v2.x / v3.0 dataset (parquet + MP4) to episode shards")
    p.add_argument("--src", required=True, help="LeRobot dataset root (holding meta/info.json)")
    p.add_argument(
        "--preset", choices=("libero", "droid", "gr1"), default=None, help="keys and checks of a known dataset family"
    )
    p.add_argument(
        "--image-keys", nargs="+", default=None, help="camera features in model order (overrides the preset)"
    )
    p.add_argument(
        "--view-names", nargs="+", default=None, help="shard view name per image key (default: the key's last part)"
    )
    p.add_argument("--state-key", default=None, help="state column (default: observation.state)")
    p.add_argument("--action-key", default=None, help="action column (default: action)")
    p.add_argument(
        "--fps-rtol", type=float, default=0.05, help="tolerated relative declared-vs-measured fps difference"
    )
    p.add_argument(
        "--fps", type=float, default=None,
        help="the data's true rate in Hz, overriding meta/info.json (LeRobot LIBERO ports declare 10 for 20 Hz "
        "data); the manifest records the override",
    )
    _add_conversion_args(p)
    p.set_defaults(func=_lerobot)


def _add_stats(sub) -> None:
    p = sub.add_parser("stats", help="per-dimension action/state mean, std, min, max, q01, q99 -> ROOT/stats.json")
    p.add_argument("--root", required=True, help="converted dataset root")
    _add_skip_corrupt(p)
    p.set_defaults(func=_stats)


def _add_text(sub) -> None:
    p = sub.add_parser("text", help="embed every distinct instruction once -> ROOT/text/<encoder>/")
    p.add_argument("--root", required=True, help="converted dataset root")
    p.add_argument(
        "--text-encoder", required=True, help="text encoder registry name (e.g. t5_v1_1_xxl, minilm_l6, tiny_text)"
    )
    p.add_argument("--path", default=None, help="local weights directory (or hub id) of the text encoder")
    p.add_argument("--batch-size", type=int, default=32, help="prompts per encoder call")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.set_defaults(func=_text)


class _Replaced(argparse.Action):
    """A flag whose value now comes from the model config: one error naming the replacement."""

    def __init__(self, option_strings, dest, field: str, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs="*", help=argparse.SUPPRESS, **kwargs)
        self.field = field

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.error(f"{option_string} was replaced by --config/--ckpt: the {self.field.replace('_', ' ')} is the "
                     f"model config's model.init_args.wam.{self.field}")


def _add_latents(sub) -> None:
    p = sub.add_parser("latents", help="run the frozen encoder once -> ROOT/latents/<encoder>-<contract>-<precision>/")
    p.add_argument("--root", required=True, help="converted dataset root")
    model = p.add_mutually_exclusive_group(required=True)
    model.add_argument(
        "--config", action="append", metavar="FILE",
        help="the training config (repeatable, merged in order, as `vjepa-wam fit --config`): its "
        "model.init_args.wam gives the encoder, its weights and input size, the views and the chunk",
    )  # fmt: skip
    model.add_argument("--ckpt", metavar="PATH", help="a training checkpoint: the model config it records")
    for flag, field in (("--encoder", "encoder"), ("--weights", "encoder_weights"), ("--image-size", "image_size"),
                        ("--chunk", "chunk"), ("--views", "views")):
        p.add_argument(flag, action=_Replaced, field=field, dest=f"replaced_{field}")
    p.add_argument("--precision", choices=("bf16", "fp16", "fp8"), default="bf16", help="latent storage precision")
    p.add_argument("--batch-size", type=int, default=8, help="clips per encoder call")
    p.add_argument("--num-workers", type=int, default=0, help="dataloader workers cutting clips")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.add_argument(
        "--stride",
        type=int,
        default=1,
        help="decision steps every S frames (the datamodule's decision_stride must be a multiple)",
    )
    p.add_argument("--clip-offsets", type=int, nargs="+", default=list(CLIP_OFFSETS_LIBERO), help="clip frame offsets")
    p.add_argument("--context-frames", type=int, default=2, help="observed leading clip frames")
    p.add_argument("--action-stride", type=int, default=1, help="frames between chunk steps")
    p.add_argument(
        "--wait-hours", type=float, default=24.0,
        help="under torchrun / srun: how long a rank that has finished its shards waits for the others (default: 24)",
    )
    _add_skip_corrupt(p)
    p.set_defaults(func=_latents)


def _add_skip_corrupt(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--skip-corrupt-shards", action="store_true",
        help="report and leave out episode shards that fail their manifest sha256 or cannot be read, instead of "
        "stopping at the first",
    )


#: why a write failed, as a user would say it
_WRITE_ERRORS = {errno.EROFS: "read-only file system", errno.EACCES: "no write permission",
                 errno.EPERM: "no write permission", errno.ENOSPC: "no space left on the device",
                 errno.EDQUOT: "disk quota exceeded", errno.ENOTDIR: "a path component is a regular file"}


def _write_problem(flag: str, target: Path, err: OSError) -> str:
    reason = _WRITE_ERRORS.get(err.errno or 0, err.strerror or str(err))
    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        free = shutil.disk_usage(_existing(target)).free / 1e6
        return (f"{flag} {target}: cannot write: {reason} ({free:.1f} MB free): free space and run the same "
                "command again (it resumes where it stopped)")
    return f"{flag} {target}: cannot write: {reason}: choose another {flag} or fix its permissions"


def _existing(path: Path) -> Path:
    """``path`` or its nearest existing ancestor."""
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_writable(flag: str, target: Path) -> None:
    """Before any work: ``target`` (created when missing) must be a directory this process can create files in.

    The probe creates and removes one temporary file in the nearest existing ancestor, so that a read-only mount,
    missing permissions and a regular file in the way are found whoever runs it (root ignores permission bits).
    """
    base = _existing(target)
    if not base.is_dir():
        what = "is a regular file" if base == target.absolute() else f"lies under {base}, a regular file"
        raise ValueError(f"{flag} {target} {what}, not a directory: choose another {flag}")
    try:
        fd, probe = tempfile.mkstemp(prefix=".vjepa-wam-write-check.", dir=base)
    except OSError as err:
        raise ValueError(_write_problem(flag, target, err)) from None
    os.close(fd)
    os.unlink(probe)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    flag, target = ("--out", Path(args.out)) if hasattr(args, "out") else ("--root", Path(args.root))
    try:
        check_writable(flag, target)
        args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"vjepa-wam-prep {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # the disk filling up (or the mount turning read-only) on the way
        if exc.errno not in _WRITE_ERRORS:
            raise
        print(f"vjepa-wam-prep {args.command}: error: {_write_problem(flag, target, exc)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
