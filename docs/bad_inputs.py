"""The table of bad inputs in docs/configuration.md: each case run through the real CLI, its message as a user sees it.

    python docs/bad_inputs.py docs/configuration.md

Prepares a tiny LIBERO-layout dataset (shards, stats, prompt embeddings, a latent cache of chunk 16) in a temporary
directory, runs ``vjepa-wam fit --config configs/tiny/joint.yaml`` (or ``pretrain.yaml``) with each bad input from
there (so paths read as a user's relative ones), and rewrites the rows between the ``bad-inputs`` markers of the page.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
START, END = "<!-- bad-inputs:start -->", "<!-- bad-inputs:end -->"
PLAIN = ["--data", "vjepa_wam.data.datamodules.JointDataModule"]  # a dataset that does not build itself
JOINT, PRETRAIN = "configs/tiny/joint.yaml", "configs/tiny/pretrain.yaml"

#: (case, config, extra arguments); ``{weights}`` / ``{renamed}`` are encoder weight files written beside the data
CASES: list[tuple[str, str, list[str]]] = [
    ("negative loss weight", JOINT, ["--model.init_args.lambda_future", "-1"]),
    ("model chunk longer than the cached chunk", JOINT, ["--model.init_args.wam.chunk", "32"]),
    ("model-only encoder swap, no cache for it", JOINT, [*PLAIN, "--model.init_args.wam.encoder", "vjepa2_tiny"]),
    ("encoder of another width", JOINT, [*PLAIN, "--model.init_args.wam.encoder", "dinov2_tiny"]),
    ("data section contradicts the model", JOINT, ["--data.init_args.encoder", "vjepa2_tiny"]),
    ("views in another order than the cache", JOINT, [*PLAIN, "--model.init_args.wam.views", "[wrist, agentview]"]),
    ("view the dataset does not store", JOINT, [*PLAIN, "--model.init_args.wam.views", "[front]"]),
    ("state width", JOINT, ["--model.init_args.wam.state_dim", "9"]),
    ("action width", JOINT, ["--model.init_args.wam.action_dim", "6"]),
    ("tubelets vs clip offsets", JOINT, ["--model.init_args.wam.future_tubelets", "3"]),
    ("dataset root that does not exist", JOINT, [*PLAIN, "--data.init_args.root", "data/libero"]),
    ("encoder weights with a renamed key (online)", PRETRAIN, ["--model.init_args.wam.encoder_weights", "{renamed}"]),
    ("encoder weights with a renamed key (cached)", JOINT,
     [*PLAIN, "--data.init_args.root", "data/weighted/root", "--model.init_args.wam.encoder_weights", "{renamed}"]),
    ("weights replaced at the cached path", JOINT,
     [*PLAIN, "--data.init_args.root", "data/weighted/root", "--model.init_args.wam.encoder_weights", "{replaced}"]),
    ("encoder weights that do not exist", JOINT, ["--model.init_args.wam.encoder_weights", "weights/missing.pt"]),
    ("global batch that cannot be met", JOINT, ["--data.init_args.global_batch_size", "7"]),
    ("accumulation contradicting the global batch", JOINT,
     ["--data.init_args.global_batch_size", "8", "--trainer.accumulate_grad_batches", "3"]),
    ("no Euler steps", JOINT, ["--model.init_args.wam.euler_steps", "0"]),
    ("a nested size of 0", JOINT, ["--model.init_args.wam.predictor.depth", "0"]),
    ("batch size 0", JOINT, ["--data.init_args.batch_size", "0"]),
    ("a fraction outside [0, 1)", JOINT, ["--data.init_args.val_fraction", "1.5"]),
    ("nan for a float", JOINT, ["--model.init_args.lambda_future", "nan"]),
    ("a misspelled key", JOINT, ["--model.init_args.euler_stepz", "3"]),
    ("a negative trainer.max_steps", JOINT, ["--trainer.max_steps", "-5"]),
    ("--ckpt_path naming a text file", JOINT, ["--ckpt_path", "{notes}"]),
]


def _weights(path: Path, seed: int = 0, rename: bool = False) -> Path:
    from data_prep.testing import write_encoder_weights

    return write_encoder_weights(path, "vjepa2_1_tiny", seed=seed, rename_key=rename)


def prepare(work: Path) -> dict[str, str]:
    """Tiny data under ``work/data``; a copy holds a latent cache encoded with ``weights/enc.pt``, whose content is
    then replaced (same path, other weights)."""
    from data_prep.latents import write_latents
    from data_prep.testing import prepare_tiny_libero
    from vjepa_wam.data.samples import SampleSpec

    root = prepare_tiny_libero(work / "data" / "tiny", stride=4, chunk=16)
    shutil.copytree(root, work / "data" / "weighted" / "root")
    _weights(work / "weights" / "enc.pt", seed=0)
    write_latents(work / "data" / "weighted" / "root", "vjepa2_1_tiny", weights="weights/enc.pt", device="cpu",
                  spec=SampleSpec(chunk=16, decision_stride=4))
    _weights(work / "weights" / "enc.pt", seed=1)
    _weights(work / "weights" / "renamed.pt", seed=0, rename=True)
    (work / "notes.ckpt").write_text("step 400: loss 0.3\n")
    return {"renamed": "weights/renamed.pt", "replaced": "weights/enc.pt", "notes": "notes.ckpt"}


def run_case(config: str, extra: list[str]) -> str:
    """What the console prints (``vjepa-wam: error: ...``) and its exit status."""
    import contextlib
    import io

    from vjepa_wam.cli import main

    argv = ["fit", "--config", config, "--data.init_args.root", "data/tiny/root", *extra]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            main(argv)
    except SystemExit as exit_:
        line = next(ln for ln in err.getvalue().splitlines() if ln.startswith("vjepa-wam: error: "))
        return f"{line.removeprefix('vjepa-wam: error: ')} (exit {exit_.code})"
    return "(accepted)"


def table(work: Path) -> str:
    files = prepare(work)
    rows = ["| case | flags (on `vjepa-wam fit --config ...`) | message |", "| --- | --- | --- |"]
    for case, config, extra in CASES:
        extra = [a.format(**files) for a in extra]
        message = run_case(config, extra).replace("|", "\\|").replace("\n", "<br>")
        flags = " ".join(a for a in extra if a not in PLAIN)
        data = " (data: `JointDataModule`)" if PLAIN[1] in extra else ""
        rows.append(f"| {case} | `{Path(config).name}` `{flags}`{data} | {message} |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("page", type=Path, help="the markdown page holding the bad-inputs markers")
    args = parser.parse_args()
    page = args.page.resolve()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shutil.copytree(REPO / "configs", work / "configs")
        os.chdir(work)
        rows = table(work)
    text = page.read_text()
    pattern = re.compile(re.escape(START) + ".*?" + re.escape(END), re.DOTALL)
    if not pattern.search(text):
        sys.exit(f"{page}: no {START} ... {END} markers")
    tmp_page = page.with_suffix(".md.tmp")
    tmp_page.write_text(pattern.sub(lambda _: f"{START}\n{rows}\n{END}", text))
    tmp_page.replace(page)


if __name__ == "__main__":
    main()
