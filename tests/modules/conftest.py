"""Shared by the training tests: a tiny synthetic LIBERO-layout dataset (episodes, stats, text, tiny-encoder
latents, built once per session) and ``run_fit``, one ``vjepa-wam fit`` through the real CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    from data_prep.testing import prepare_tiny_libero

    return prepare_tiny_libero(tmp_path_factory.mktemp("tiny"), stride=4, chunk=16)


def _run_fit(config: str, root: Path, runs: Path, *extra: str):
    """``fit`` of a repository config on the dataset at ``root``, TensorBoard logs under ``runs``; the CLI object."""
    from vjepa_wam.cli import run_cli

    argv = ["fit", "--config", str(REPO / config), "--data.init_args.root", str(root),
            "--trainer.logger.init_args.save_dir", str(runs), *extra]  # fmt: skip
    return run_cli(argv)


@pytest.fixture
def run_fit():
    return _run_fit
