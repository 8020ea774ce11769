"""TensorBoard dashboards: a server on 127.0.0.1 lists the expected tags of a tiny run through its HTTP API."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration  # a TensorBoard server

EXPECTED_SCALARS = {"train/loss", "train/loss_action", "train/loss_future", "train/future_cos", "train/grad_norm",
                    "lr-AdamW", "perf/samples_per_s", "perf/data_wait_fraction"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str):
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def test_tensorboard_http_api_lists_scalars_images_and_text(run_fit, tiny_root, tmp_path):
    cli = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "runs")
    run = Path(cli.trainer.logger.log_dir).relative_to(tmp_path / "runs").as_posix()
    port = _free_port()
    tb = subprocess.Popen(
        [sys.executable, "-m", "tensorboard.main", "--logdir", str(tmp_path / "runs"), "--host", "127.0.0.1",
         "--port", str(port), "--reload_interval", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        base = f"http://127.0.0.1:{port}/data/plugin"
        deadline, scalars = time.time() + 90, {}
        while time.time() < deadline:
            try:
                scalars = _get(f"{base}/scalars/tags").get(run, {})
                if EXPECTED_SCALARS <= set(scalars):
                    break
            except OSError:
                pass
            time.sleep(1)
        assert EXPECTED_SCALARS <= set(scalars), sorted(scalars)
        assert "latents/future_pca" in _get(f"{base}/images/tags").get(run, {})
        assert "config/text_summary" in _get(f"{base}/text/tags").get(run, [])
        request = urllib.request.Request(f"{base}/hparams/experiment", data=b'{"experimentName": ""}',
                                         headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(request, timeout=5) as r:
            experiment = r.read()
        assert b"hp/final_loss" in experiment and b"lambda_future" in experiment
    finally:
        tb.terminate()
        tb.wait(timeout=10)
