"""Tiny world-action checkpoints (configs/tiny/joint.yaml: written directly in Lightning's layout, or fit 2 steps on
the synthetic LIBERO layout), and ``vjepa-wam serve`` in a subprocess."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def write_checkpoint(path: Path, configs: list[Path], overrides: str = "", seed: int = 0) -> Path:
    """A world-action checkpoint in Lightning's layout (state dict, hyper-parameters, the stages' own metadata)
    of a freshly built module of ``configs`` (+ YAML ``overrides``), with small random gates so that every input
    matters: what a fit writes, without the fit."""
    import torch

    from tests.models.tiny import randomize_zero_inits
    from vjepa_wam.cli import build_module_from_config
    from vjepa_wam.data.normalization import Normalizer

    extra = []
    if overrides:
        extra = [path.with_suffix(".overrides.yaml")]
        extra[0].write_text(overrides)
    torch.manual_seed(seed)
    module = build_module_from_config([str(c) for c in configs] + [str(e) for e in extra], device="cpu")
    randomize_zero_inits(module.model, std=0.2)
    action_dim, state_dim = module.model.expert.action_dim, module.wam.state_dim
    stats = {"actions": {"q01": [-1.0] * action_dim, "q99": [1.0] * action_dim},
             "state": {"q01": [-2.0] * state_dim, "q99": [2.0] * state_dim}}
    module.normalizer_state = Normalizer(stats).state_dict()
    hparams = {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v for k, v in module.hparams.items()}
    hparams.update(_class_path="vjepa_wam.modules.WorldActionTraining",
                   _instantiator="lightning.pytorch.cli.instantiate_module")  # as LightningCLI saves them
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": hparams, "global_step": 7, "epoch": 0,
            "pytorch-lightning_version": "2.6.6"}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="session")
def tiny_layout_checkpoint(tmp_path_factory) -> Path:
    """configs/tiny/joint.yaml's model (two 64 px views, 8-d state, chunk 16 x 7) as a checkpoint, built in seconds."""
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt", [REPO / "configs/tiny/joint.yaml"])


@pytest.fixture(scope="session")
def demo_layout_checkpoint(tmp_path_factory) -> Path:
    """configs/demo.yaml's views and dims (one 64 px agentview) on the tiny sizes, for the demo task."""
    overrides = ("model:\n  init_args:\n    wam:\n      encoder: vjepa2_1_tiny_p16\n      text_encoder: tiny_text\n"
                 "      views: [agentview]\n      euler_steps: 4\n")
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "demo.ckpt", [REPO / "configs/tiny/joint.yaml"],
                            overrides)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from data_prep.testing import prepare_tiny_libero
    from vjepa_wam.cli import run_cli

    base = tmp_path_factory.mktemp("serve_tiny")
    root = prepare_tiny_libero(base / "root", stride=4, chunk=16)
    cli = run_cli(["fit", "--config", str(REPO / "configs/tiny/joint.yaml"), "--data.init_args.root", str(root),
                   "--trainer.logger.init_args.save_dir", str(base / "runs"), "--trainer.max_steps", "2"])
    return Path(cli.trainer.checkpoint_callback.last_model_path)


@contextlib.contextmanager
def _serving(args: list[str], log: Path, timeout_s: float = 300.0) -> Iterator[tuple[int, Path]]:
    """``vjepa-wam serve --port 0 ARGS`` in a subprocess: yields (port, its log file) once it listens."""
    from vjepa_wam.serve.process import serve_subprocess

    with serve_subprocess(args, log, timeout_s=timeout_s) as server:
        yield server.port, log


@pytest.fixture
def serving(tmp_path):
    """``serving(args)``: a context manager running ``vjepa-wam serve`` (see ``_serving``)."""
    return lambda args: _serving(list(args), tmp_path / f"server-{time.monotonic_ns()}.log")
