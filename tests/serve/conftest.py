"""A tiny world-action checkpoint (configs/tiny/joint.yaml, 2 steps on the synthetic LIBERO layout), built once, and
``vjepa-wam serve`` in a subprocess."""

from __future__ import annotations

import contextlib
import re
import selectors
import subprocess
import sys
import time
from collections.abc import Iterator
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


@contextlib.contextmanager
def _serving(args: list[str], log: Path, timeout_s: float = 300.0) -> Iterator[tuple[int, Path]]:
    """``vjepa-wam serve --port 0 ARGS`` in a subprocess: yields (port, its log file) once it listens."""
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "vjepa_wam", "serve", "--port", "0", *args],
                                stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        deadline, port = time.monotonic() + timeout_s, None
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            while port is None:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the server did not start (exit {proc.poll()}): {log.read_text()[-3000:]}")
                if sel.select(timeout=1.0):
                    match = re.search(r"listening on ws://[\d.]+:(\d+)", proc.stdout.readline())
                    port = int(match.group(1)) if match else None
        yield port, log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def serving(tmp_path):
    """``serving(args)``: a context manager running ``vjepa-wam serve`` (see ``_serving``)."""
    return lambda args: _serving(list(args), tmp_path / f"server-{time.monotonic_ns()}.log")
