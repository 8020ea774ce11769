"""A tiny world-action checkpoint (configs/tiny/joint.yaml, 2 steps on the synthetic LIBERO layout), built once."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from data_prep.synthetic import prepare_tiny_libero
    from vjepa_wam.cli import run_cli

    base = tmp_path_factory.mktemp("serve_tiny")
    root = prepare_tiny_libero(base / "root", stride=4, chunk=16)
    cli = run_cli(["fit", "--config", str(REPO / "configs/tiny/joint.yaml"), "--data.init_args.root", str(root),
                   "--trainer.logger.init_args.save_dir", str(base / "runs"), "--trainer.max_steps", "2"])
    return Path(cli.trainer.checkpoint_callback.last_model_path)
