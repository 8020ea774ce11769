"""The bad-input table of docs/integrity.md: runs every case on tiny data and records the message a user sees.

    python docs/integrity_cases.py            # prints the table
    python docs/integrity_cases.py --write    # replaces the table between the markers in docs/integrity.md

Each case builds its input under a temporary directory (written as ``DATA`` in the table), runs the real command
or API, and keeps the lines it printed to stderr (progress bars left out), the exception it raised or the warning
it gave.  Checksum prefixes are those of the seeded tiny data, so the table is the same on every run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import shutil
import sys
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

from data_prep.cli import main as prep
from data_prep.libero_hdf5 import LiberoHDF5Source
from data_prep.shards import write_dataset
from vjepa_wam.models.config import WAMConfig
from data_prep.testing import (
    LeRobotSpec,
    flip_bit,
    relist_shard,
    write_foreign_tar,
    write_lerobot_dataset,
    write_libero_hdf5,
    write_model_config,
)

DOC = Path(__file__).with_name("integrity.md")
BEGIN, END = "<!-- bad-inputs:begin -->", "<!-- bad-inputs:end -->"
SHA256_PREFIX = re.compile(r"\b[0-9a-f]{12}\.\.\.")  # the 12-hex-digit prefixes the errors print
SPATIAL_TASK = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"


def _stderr_lines(text: str) -> str:
    lines = [line.strip() for line in re.split(r"[\r\n]", text)]
    return " / ".join(line for line in lines if line and "%|" not in line and not line.startswith("INFO"))


def run_prep(argv: list[str]) -> str:
    """What ``vjepa-wam-prep argv`` prints to stderr (its error, notes and skipped shards)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prep(argv)
    return _stderr_lines(err.getvalue())


def raised(call: Callable[[], object]) -> str:
    """The exception ``call`` raises (type and message), or its first warning."""
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("always")
        try:
            call()
        except Exception as exc:  # noqa: BLE001 - recorded for the table
            return f"{type(exc).__name__}: {exc}"
    useful = [w for w in caught if "deprecated" not in str(w.message)]
    return f"{useful[0].category.__name__}: {useful[0].message}" if useful else "(nothing)"


class Cases:
    """One method per row; each returns (case, where it shows, message)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        src = tmp / "src" / "libero_goal"
        write_libero_hdf5(src / "open_the_drawer_demo.hdf5", 2, 12, 16, "open the middle drawer", seed=1)
        write_libero_hdf5(src / "push_the_plate_demo.hdf5", 2, 10, 16, "push the plate to the front", seed=2)
        self.src = tmp / "src"
        self.root = tmp / "root"
        write_dataset(LiberoHDF5Source(self.src), self.root, shard_size=1)

    def fresh_root(self, name: str) -> Path:
        root = self.tmp / name
        shutil.copytree(self.root, root)
        return root

    def bit_flip_stats(self):
        root = self.fresh_root("flip")
        flip_bit(root / "shards" / "episodes-000002.tar")
        return "A bit flipped in an episode shard", "`vjepa-wam-prep stats`", run_prep(["stats", "--root", str(root)])

    def bit_flip_stats_skipped(self):
        root = self.fresh_root("flip_skip")
        flip_bit(root / "shards" / "episodes-000002.tar")
        message = run_prep(["stats", "--root", str(root), "--skip-corrupt-shards"])
        return "The same, skipped", "`vjepa-wam-prep stats --skip-corrupt-shards`", message

    def bit_flip_latents(self):
        root = self.fresh_root("flip_latents")
        flip_bit(root / "shards" / "episodes-000001.tar", 0.7)
        config = write_model_config(self.tmp / "model.yaml", encoder="vjepa2_1_tiny", chunk=4)
        argv = ["latents", "--root", str(root), "--config", str(config), "--device", "cpu"]
        return "A bit flipped in an episode shard", "`vjepa-wam-prep latents`", run_prep(argv)

    def foreign_tar(self):
        root = self.fresh_root("foreign")
        write_foreign_tar(root / "shards" / "episodes-000003.tar")
        relist_shard(root, "shards/episodes-000003.tar")
        return ("A foreign tar listed as a shard (manifest checksum updated)", "`vjepa-wam-prep stats` (and every "
                "reader)", run_prep(["stats", "--root", str(root)]))

    def foreign_tar_unlisted(self):
        root = self.fresh_root("foreign2")
        write_foreign_tar(root / "shards" / "episodes-000003.tar")
        return "A foreign tar in a shard's place", "`vjepa-wam-prep stats`", run_prep(["stats", "--root", str(root)])

    def garbled(self):
        root = self.fresh_root("garbled")
        (root / "shards" / "episodes-000000.tar").write_bytes(np.random.default_rng(0).bytes(4096))
        return "Random bytes in a shard's place", "`vjepa-wam-prep stats`", run_prep(["stats", "--root", str(root)])

    def missing_shard(self):
        root = self.fresh_root("missing")
        (root / "shards" / "episodes-000000.tar").unlink()
        return "A shard the manifest lists is missing", "`vjepa-wam-prep stats`", run_prep(
            ["stats", "--root", str(root)])

    def other_manifest(self):
        root = self.fresh_root("other_manifest")
        (root / "manifest.json").write_text(json.dumps({"format": "something/else", "shards": []}))
        return "A manifest of another format", "`vjepa-wam-prep stats` (and the datamodule)", run_prep(
            ["stats", "--root", str(root)])

    def _source_with_nan(self, name: str, row: int) -> Path:
        """A copy of the LIBERO source with a NaN in row ``row`` of ``data/demo_1/actions`` of one file."""
        src = self.tmp / name
        shutil.copytree(self.src, src)
        with h5py.File(src / "libero_goal" / "push_the_plate_demo.hdf5", "r+") as f:
            actions = f["data/demo_1/actions"][()]
            actions[row, 2] = np.nan
            f["data/demo_1/actions"][...] = actions
        return src

    def nan_action(self):
        src = self._source_with_nan("nan_src", 5)
        out = self.tmp / "nan_out"
        message = run_prep(["libero-hdf5", "--src", str(src), "--out", str(out), "--shard-size", "1"])
        (src / "libero_goal" / "push_the_plate_demo.hdf5").unlink()
        rerun = run_prep(["libero-hdf5", "--src", str(src), "--out", str(out), "--shard-size", "1"])
        return ("A NaN action in a LIBERO HDF5; then the re-run into the same `--out` with the file removed",
                "`vjepa-wam-prep libero-hdf5`", f"{message}; re-run: {rerun or '(converts; no message)'}")

    def nan_action_shifted(self):
        src = self._source_with_nan("nan_shifted_src", 9)
        argv = ["libero-hdf5", "--src", str(src), "--out", str(self.tmp / "nan_shifted_out"), "--frame-alignment",
                "observation_after_action"]
        return ("A NaN in row 9 of `data/demo_1/actions` of a file stored observation-after-action (shifted by one "
                "step on conversion)", "`vjepa-wam-prep libero-hdf5`", run_prep(argv))

    def garbled_manifest_json(self):
        root = self.fresh_root("garbled_json")
        text = (root / "manifest.json").read_text()
        (root / "manifest.json").write_text(text[:200] + '"' + text[200:])
        return ("A `manifest.json` that is not valid JSON", "`vjepa-wam-prep stats` (and the datamodule)",
                run_prep(["stats", "--root", str(root)]))

    def out_is_a_file(self):
        (self.tmp / "taken").write_text("a file")
        return ("`--out` names a regular file", "`vjepa-wam-prep libero-hdf5` (every prep command's output)",
                run_prep(["libero-hdf5", "--src", str(self.src), "--out", str(self.tmp / "taken")]))

    def checkpoints(self):
        import torch

        from vjepa_wam.core.checkpoint_file import read_checkpoint

        (self.tmp / "notes.ckpt").write_text("step 400: loss 0.3\n")
        good = self.tmp / "good.ckpt"
        torch.save({"state_dict": {"w": torch.zeros(64, 64)}, "vjepa_wam": {"stage": "world_action"}}, good)
        (self.tmp / "cut.ckpt").write_bytes(good.read_bytes()[:4096])
        shown = [raised(lambda p=p: read_checkpoint(self.tmp / p)) for p in ("notes.ckpt", "cut.ckpt")]
        return ("`--ckpt_path` naming a text file; a truncated checkpoint", "`vjepa-wam fit/validate/test`, "
                "`init_predictor_from`, `serve`, `export`", "; ".join(shown))

    def other_seed(self):
        argv = ["libero-hdf5", "--src", str(self.src), "--out", str(self.tmp / "seeded"), "--shuffle-seed", "0"]
        run_prep(argv)
        return ("A finished dataset re-run with another `--shuffle-seed`", "`vjepa-wam-prep libero-hdf5`",
                run_prep([*argv[:-1], "3"]))

    def finished_shard_flipped(self):
        root = self.fresh_root("rewrite")
        flip_bit(root / "shards" / "episodes-000001.tar")
        return ("A finished shard damaged, the conversion re-run", "`vjepa-wam-prep libero-hdf5`",
                run_prep(["libero-hdf5", "--src", str(self.src), "--out", str(root), "--shard-size", "1"]))

    def declared_fps(self):
        src = write_lerobot_dataset(self.tmp / "lerobot", LeRobotSpec(fps=20.0, declared_fps=10.0, n_episodes=1, T=8))
        argv = ["lerobot", "--src", str(src), "--out", str(self.tmp / "lr"), "--preset", "libero"]
        return "`meta/info.json` declares 10 fps, `--preset libero` expects 20", "`vjepa-wam-prep lerobot`", run_prep(
            argv)

    def timestamps_fps(self):
        src = self.tmp / "lerobot"
        argv = ["lerobot", "--src", str(src), "--out", str(self.tmp / "lr2")]
        return "Timestamps at 20 fps, `meta/info.json` declares 10", "`vjepa-wam-prep lerobot` (no preset)", run_prep(
            argv)

    def alignment_unknown(self):
        src = self.tmp / "align_src"
        write_libero_hdf5(src / "mine_demo.hdf5", 1, 8, 16, "stack the cups")
        with h5py.File(src / "mine_demo.hdf5", "r+") as f:
            del f["data/demo_0/states"]
        return ("A LIBERO-layout file without `states` or `frame_alignment`", "`vjepa-wam-prep libero-hdf5`",
                run_prep(["libero-hdf5", "--src", str(src), "--out", str(self.tmp / "align_out")]))

    def paper_set(self):
        src = self.tmp / "spatial"
        write_libero_hdf5(src / f"{SPATIAL_TASK}_demo.hdf5", 3, 8, 16, "Pick the akita black bowl ...")
        return ("A LIBERO conversion that is not the paper's set", "`vjepa-wam-prep libero-hdf5` (and `lerobot "
                "--preset libero`)", run_prep(["libero-hdf5", "--src", str(src), "--out", str(self.tmp / "sp")]))

    def datamodule_flip(self):
        from data_prep.testing import prepare_tiny_libero
        from vjepa_wam.data.datamodules import JointDataModule

        root = prepare_tiny_libero(self.tmp / "tiny", n_files=2, n_demos=1, T=12, image_size=32, stride=4, chunk=4)
        flip_bit(next(root.glob("latents/*/shards/latents-000001.tar")), 0.6)
        kwargs = {"root": str(root), "wam": WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=4),
                  "decision_stride": 4, "batch_size": 2, "num_workers": 0}
        strict = raised(lambda: list(JointDataModule(**kwargs).train_dataloader()))
        skipped = raised(lambda: list(JointDataModule(**kwargs, skip_corrupt_shards=True).train_dataloader()))
        return ("A bit flipped in a latent shard; with `skip_corrupt_shards: true`", "training (the datamodule's "
                "stream)", f"{strict}; skipped: {skipped}")

    def render_size(self):
        from vjepa_wam.sim.evaluate import check_render_size

        frames = {"agentview": np.zeros((2, 256, 256, 3), np.uint8)}
        return ("Rollouts render 256 px, the training data holds 128 px", "evaluation (callback and "
                "`python -m vjepa_wam.sim.evaluate run --data-root`)",
                raised(lambda: check_render_size(frames, {"agentview": (128, 128)})))

    def lost_episode(self):
        from vjepa_wam.sim import list_episodes, run_evaluation

        class Still:
            def act(self, requests):
                return [np.zeros((8, 7)) for _ in requests]

        out = self.tmp / "rollouts" / "episodes.jsonl"
        summary = run_evaluation("demo", {"no_such_option": 1}, list_episodes("demo", ["red"], 1), Still(),
                                 out_jsonl=out, timeout_s=120)
        (record,) = summary.records
        shown = {k: record[k] for k in ("success", "lost", "failure_reason", "infra_failures")}
        return ("A rollout episode whose simulator cannot be built (a worker crash or timeout likewise), retried "
                "once", "`episodes.jsonl` and the tables", f"{json.dumps(shown)}; pooled: "
                f"{json.dumps(summary.tables['pooled'], sort_keys=True)}")

    def rows(self) -> list[tuple[str, str, str]]:
        names = ["bit_flip_stats", "bit_flip_stats_skipped", "bit_flip_latents", "datamodule_flip", "foreign_tar",
                 "foreign_tar_unlisted", "garbled", "missing_shard", "other_manifest", "nan_action",
                 "nan_action_shifted",
                 "garbled_manifest_json", "out_is_a_file", "checkpoints", "other_seed",
                 "finished_shard_flipped", "declared_fps", "timestamps_fps", "alignment_unknown", "paper_set",
                 "render_size", "lost_episode"]
        return [getattr(self, name)() for name in names]


def table(tmp: Path, rows: list[tuple[str, str, str]]) -> str:
    out = ["| Case | Where | What the user sees |", "| --- | --- | --- |"]
    for case, where, message in rows:
        text = message.replace(str(tmp), "DATA").replace("|", "\\|")
        # A shard's sha256 hashes latents (bf16 encoder outputs) or float arrays: its bytes depend on the CPU's
        # kernels, so the table shows where a checksum goes, not its value.
        text = SHA256_PREFIX.sub("<sha256>", text)
        out.append(f"| {case} | {where} | `{text}` |")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true", help=f"replace the table in {DOC}")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        text = table(Path(tmp), Cases(Path(tmp)).rows())
    if not args.write:
        print(text)
        return
    doc = DOC.read_text()
    start, end = doc.index(BEGIN) + len(BEGIN), doc.index(END)
    from vjepa_wam.core.io import write_text_atomic

    write_text_atomic(DOC, doc[:start] + "\n" + text + "\n" + doc[end:])
    print(f"table of {text.count(chr(10)) - 1} cases -> {DOC}", file=sys.stderr)


if __name__ == "__main__":
    main()
