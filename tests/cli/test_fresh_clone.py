"""The fresh-clone commands, exactly as the README gives them, in order, in an empty directory (console script)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
PRETRAIN = "vjepa-wam fit --config configs/tiny/pretrain.yaml"
JOINT = "vjepa-wam fit --config configs/tiny/joint.yaml --ckpt_path runs/tiny_pretrain/version_0/checkpoints/last.ckpt"


def _console(command: str, cwd: Path) -> subprocess.CompletedProcess:
    argv = command.split()
    script = Path(sys.executable).with_name(argv[0])
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([str(script), *argv[1:]], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=900, check=False)


@pytest.mark.integration
def test_pretrain_then_joint_from_a_fresh_directory(tmp_path):
    shutil.copytree(REPO / "configs", tmp_path / "configs")
    pre = _console(PRETRAIN, tmp_path)
    assert pre.returncode == 0, pre.stderr[-4000:]
    ckpt = tmp_path / "runs/tiny_pretrain/version_0/checkpoints/last.ckpt"
    assert ckpt.is_file()
    joint = _console(JOINT, tmp_path)
    assert joint.returncode == 0, joint.stderr[-4000:]
    assert "initialized predictor from" in joint.stderr + joint.stdout
    saved = torch.load(tmp_path / "runs/tiny_joint/version_0/checkpoints/last.ckpt", map_location="cpu",
                       weights_only=False)
    assert saved["global_step"] == 4 and saved["vjepa_wam"]["stage"] == "world_action"
    pretrained = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    assert any(k.startswith("model.predictor.") for k in saved["state_dict"])
    assert set(pretrained) and all(k.startswith("predictor.") for k in pretrained)
