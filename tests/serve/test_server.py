"""``vjepa-wam serve`` answers openpi-client 0.1.2, run from its own venv, as a robot-side process would."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
CLIENT_SCRIPT = Path(__file__).with_name("openpi_client_script.py")


@pytest.fixture(scope="session")
def openpi_python(client_python) -> Path:
    """An interpreter with openpi-client 0.1.2 (it pins numpy < 2 and imports typing_extensions without declaring
    it, so it gets its own venv): the one ``make client-venv`` builds (tests/conftest.py)."""
    return client_python


def test_openpi_client_gets_actions_errors_and_batches(tiny_checkpoint, openpi_python, serving):
    with serving(["--config", str(REPO / "configs/tiny/joint.yaml"), "--ckpt_path", str(tiny_checkpoint),
                       "--api-key", "s3cret"]) as (port, log):
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30) as reply:
            assert reply.status == 200 and reply.read() == b"OK\n"
        run = subprocess.run([openpi_python, str(CLIENT_SCRIPT), str(port), "s3cret"], capture_output=True, text=True,
                             timeout=600, env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
        assert run.returncode == 0, run.stderr[-3000:]
        out = json.loads(run.stdout.splitlines()[-1])
    meta = out["metadata"]
    assert meta["views"] == ["agentview", "wrist"]
    assert (meta["chunk"], meta["action_dim"], meta["state_dim"]) == (16, 7, 8)
    assert meta["expected_keys"] == ["observation/image", "observation/wrist_image", "observation/state", "prompt"]
    assert meta["past_image_keys"] == {"agentview": "observation/image_past", "wrist": "observation/wrist_image_past"}
    assert out["actions"] == {"shape": [16, 7], "dtype": "float32", "finite": True}
    assert out["other_size_shape"] == [16, 7]
    errors = out["errors"]
    assert "ValueError: observation lacks ['observation/state']" in errors["no_state"]
    assert "'observation/state' must hold 8 numbers, got shape (7,)" in errors["short_state"]
    assert "'observation/image' must be a (H, W, 3) uint8 image, got float32" in errors["float_image"]
    assert out["served_after_errors"]
    assert "401" in out["no_key"]
    assert out["past_frame_max_diff"] < 1e-6
    assert out["max_batch"] >= 2  # three clients in lockstep share forward passes
    assert out["batched_max_diff"] < 1e-5
    text = log.read_text()
    assert text.count("bad observation from") == 3 and "missing or wrong API key" in text


def test_bad_arguments_are_one_clear_error(tiny_checkpoint, tmp_path):
    overlay = tmp_path / "other.yaml"
    overlay.write_text("model:\n  init_args:\n    wam: {chunk: 32}\n")
    run = subprocess.run([sys.executable, "-m", "vjepa_wam", "serve", "--config", str(REPO / "configs/tiny/joint.yaml"),
                          "--config", str(overlay), "--ckpt_path", str(tiny_checkpoint), "--port", "0"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode != 0
    assert "does not describe this checkpoint: model.init_args.wam.chunk: config 32, checkpoint 16" in run.stderr
