"""The robot side: an export copied to another machine's folder (the run deleted) serves the light client from a
numpy < 2 environment, episode starts included; the server answers ``/healthz`` while a 4000 x 4000 frame is being
decided."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("light_client_script.py")


def test_a_copied_export_serves_the_light_client_with_the_run_deleted(tmp_path, client_python, serving):
    from data_prep.testing import write_encoder_weights
    from tests.serve.conftest import write_checkpoint
    from vjepa_wam.policy.export import export

    run = tmp_path / "run"
    run.mkdir()
    weights = write_encoder_weights(run / "encoder.pt", "vjepa2_1_tiny", seed=1)
    ckpt = write_checkpoint(run / "last.ckpt", [REPO / "configs/tiny/joint.yaml"],
                            f"model:\n  init_args:\n    wam: {{encoder_weights: {weights}}}\n")
    export(ckpt, run / "exported")
    robot = tmp_path / "robot" / "policy"
    shutil.copytree(run / "exported", robot)
    shutil.rmtree(run)
    with serving(["--model", str(robot), "--batch-window-ms", "0"]) as (port, log):
        script = subprocess.run([client_python, str(SCRIPT), str(port)], capture_output=True, text=True, timeout=600,
                                env={**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
                                     "PYTHONPATH": str(REPO)})
        assert script.returncode == 0, script.stderr[-3000:]
        out = json.loads(script.stdout.splitlines()[-1])
        health = _healthz_during_a_huge_frame(port)
    assert out["numpy"].startswith("1.") and not out["torch_imported"]
    assert out["identity"]["kind"] == "export" and len(out["identity"]["manifest_sha256"]) == 64
    # same server, same single-row computation: bit-equal; without the reset episode 1's frame leaks in
    assert out["after_reset_max_diff"] == 0.0 and out["without_reset_max_diff"] > 1e-4
    assert "'noise' holds non-finite values" in out["nan_noise"]
    assert out["after_refusal"] == [16, 7] and out["reconnects"] == 1
    assert out["robot"] == {"steps": 12, "requests": 3, "finite": True}
    assert health["answered_during"] >= 1, health  # answered while the decision ran (no timing asserted)
    assert health["huge_reply"] == [16, 7]


def _healthz_during_a_huge_frame(port: int) -> dict:
    """Sends one observation of two 4000 x 4000 frames and polls ``/healthz`` until it is answered."""
    from websockets.sync.client import connect

    from vjepa_wam.serve.protocol import packb, unpackb

    big = np.random.default_rng(0).integers(0, 256, (4000, 4000, 3), dtype=np.uint8)
    obs = {"observation/image": big, "observation/wrist_image": big, "observation/state": np.zeros(8, np.float32),
           "prompt": "put the bowl on the plate"}
    result: dict = {}

    def huge() -> None:
        with connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None) as conn:
            conn.recv()
            result["sent_at"] = time.monotonic()
            conn.send(packb(obs))
            result["huge_reply"] = list(unpackb(conn.recv(timeout=600))["actions"].shape)
            result["done_at"] = time.monotonic()

    thread = threading.Thread(target=huge)
    thread.start()
    during, slowest = 0, 0.0
    while thread.is_alive():
        t0 = time.monotonic()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30) as reply:
            assert reply.read() == b"OK\n"
        t1 = time.monotonic()
        if "sent_at" in result and t0 > result["sent_at"] and thread.is_alive():
            during, slowest = during + 1, max(slowest, t1 - t0)
        time.sleep(0.05)
    thread.join()
    return {"answered_during": during, "slowest_health_s": slowest, "huge_reply": result.get("huge_reply"),
            "huge_s": result.get("done_at", 0) - result.get("sent_at", 0)}
