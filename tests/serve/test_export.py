"""``vjepa-wam export``: safetensors + config.json + model card that ``WAMPolicy.from_pretrained`` loads strictly."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.serve.test_policy import requests
from vjepa_wam.cli import run_cli
from vjepa_wam.policy import WAMPolicy
from vjepa_wam.policy.export import export, read_export, write_manifest

REPO = Path(__file__).resolve().parents[2]


def test_export_is_a_hub_folder_that_loads_strictly(tiny_layout_checkpoint, tmp_path):
    evaluation = {"success_rate": 0.875, "episodes": 24, "per_instruction": {"open the drawer": 0.75}, "date": "x"}
    (tmp_path / "eval.json").write_text(json.dumps(evaluation))
    out = tmp_path / "exported"
    run_cli(["export", "--ckpt_path", str(tiny_layout_checkpoint), "--out", str(out), "--config",
             str(REPO / "configs/tiny/joint.yaml"), "--eval-json", str(tmp_path / "eval.json")])
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "config.json", "manifest.json", "model.safetensors"]
    raw = (out / "model.safetensors").read_bytes()  # safetensors: a little-endian header length, a JSON header
    header = json.loads(raw[8 : 8 + struct.unpack("<Q", raw[:8])[0]])
    assert header["__metadata__"] == {"format": "pt"} and "expert.pos_embed" in header
    config = json.loads((out / "config.json").read_text())
    model = config["model"]  # the model's settings, whole (WAMConfig)
    assert config["format"] == "vjepa_wam.policy/2" and model["views"] == ["agentview", "wrist"]
    assert (model["encoder"], model["chunk"], model["state_dim"]) == ("vjepa2_1_tiny", 16, 8)
    assert len(config["normalizer"]["actions_low"]) == 7 and config["training"]["global_step"] == 7
    card = (out / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: vjepa_wam\n") and "**0.875** over 24" in card
    assert "| open the drawer | 0.750 |" in card and "TinySyntheticDataModule" in card
    batch = requests(2)
    np.testing.assert_allclose(np.stack(WAMPolicy.from_pretrained(out).act(batch)),
                               np.stack(WAMPolicy.from_checkpoint(tiny_layout_checkpoint).act(batch)), atol=0, rtol=0)


def test_strict_loading_refuses_what_does_not_fit(tiny_layout_checkpoint, tmp_path):
    out = export(tiny_layout_checkpoint, tmp_path / "exported")
    config = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**config, "extra_field": 1}))
    write_manifest(out)  # signed again: the checks behind the manifest's
    with pytest.raises(ValueError, match=r"unknown fields \['extra_field'\]"):
        read_export(out)
    (out / "config.json").write_text(json.dumps({**config, "model": {**config["model"], "chunk_size": 8}}))
    write_manifest(out)
    with pytest.raises(ValueError, match=r"model: unknown fields \['chunk_size'\], missing fields \[\]"):
        read_export(out)
    (out / "config.json").write_text(json.dumps({**config, "model": {**config["model"], "chunk": 8}}))
    write_manifest(out)
    with pytest.raises(RuntimeError, match="size mismatch"):
        WAMPolicy.from_pretrained(out)
    flat = {k: v for k, v in config.items() if k != "model"} | config["model"] | {"format": "vjepa_wam.policy/1"}
    (out / "config.json").write_text(json.dumps(flat))  # an export of the earlier format: the model's fields flat
    write_manifest(out)
    with pytest.raises(ValueError, match=r"format 'vjepa_wam.policy/1' is an older export .*: re-export the "
                                         r"checkpoint with `vjepa-wam export"):
        read_export(out)
    with pytest.raises(FileNotFoundError, match="vjepa-wam export"):
        read_export(tmp_path)


def test_a_failed_export_leaves_the_folder_as_it_was(tiny_layout_checkpoint, tmp_path):
    good = export(tiny_layout_checkpoint, tmp_path / "exported")
    before = {p.name: p.read_bytes() for p in good.iterdir()}
    ckpt = torch.load(tiny_layout_checkpoint, map_location="cpu", weights_only=False)
    del ckpt["state_dict"]["model.expert.pos_embed"]
    torch.save(ckpt, tmp_path / "broken.ckpt")
    with pytest.raises(RuntimeError, match="expert.pos_embed"):
        export(tmp_path / "broken.ckpt", good)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        export(tiny_layout_checkpoint, good, eval_json=tmp_path / "missing.json")
    assert {p.name: p.read_bytes() for p in good.iterdir()} == before


def test_encoder_weights_that_changed_since_training_are_refused(tiny_layout_checkpoint, tmp_path):
    out = export(tiny_layout_checkpoint, tmp_path / "exported")
    config = json.loads((out / "config.json").read_text())
    assert config["encoder_weights_sha256"] is None  # the tiny encoder's seeded init
    (out / "config.json").write_text(json.dumps({**config, "encoder_weights_sha256": "0" * 64}))
    write_manifest(out)
    with pytest.raises(ValueError, match=r"'vjepa2_1_tiny': its seeded init \(no weights\) now has sha256 None, "
                                         r"the policy was trained with 0{64}: its latents would differ"):
        WAMPolicy.from_pretrained(out)


def test_an_export_travels_alone_and_any_changed_file_is_refused_by_name(tmp_path):
    """The encoder's weights live in the run; the export copied elsewhere holds them, the run deleted."""
    import shutil

    from data_prep.testing import write_encoder_weights
    from tests.serve.conftest import write_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    weights = write_encoder_weights(run / "encoder.pt", "vjepa2_1_tiny", seed=3)
    ckpt = write_checkpoint(run / "last.ckpt", [REPO / "configs/tiny/joint.yaml"],
                            f"model:\n  init_args:\n    wam: {{encoder_weights: {weights}}}\n")
    batch = requests(2)
    before = np.stack(WAMPolicy.from_checkpoint(ckpt).act(batch))
    out = export(ckpt, run / "exported")
    config = json.loads((out / "config.json").read_text())
    assert config["model"]["encoder_weights"] == "encoder/encoder.pt" and config["encoder_weights_sha256"] is not None
    assert "/" not in json.dumps({k: v for k, v in config["model"].items() if k.endswith(("weights", "path"))}).replace(
        "encoder/encoder.pt", "")  # relative paths only
    assert {p.name: p.stat().st_mode & 0o777 for p in out.rglob("*") if p.is_file()}["model.safetensors"] == 0o644
    copy = tmp_path / "robot" / "policy"
    shutil.copytree(out, copy)
    shutil.rmtree(run)
    np.testing.assert_allclose(np.stack(WAMPolicy.from_pretrained(copy).act(batch)), before, atol=0, rtol=0)

    files = sorted(p.relative_to(copy).as_posix() for p in copy.rglob("*") if p.is_file())
    assert files == ["README.md", "config.json", "encoder/encoder.pt", "manifest.json", "model.safetensors"]
    for name in files:
        tampered = tmp_path / f"tampered-{name.replace('/', '_')}"
        shutil.copytree(copy, tampered)
        raw = bytearray((tampered / name).read_bytes())
        raw[len(raw) // 2] ^= 0x01  # one flipped bit
        (tampered / name).write_bytes(bytes(raw))
        message = "manifest.json" if name == "manifest.json" else f"{tampered / name} does not match its sha256"
        with pytest.raises(ValueError, match=re.escape(message)):
            read_export(tampered)
    edited = json.loads((copy / "config.json").read_text())
    edited["normalizer"]["actions_high"][0] += 0.5
    (copy / "config.json").write_text(json.dumps(edited))
    with pytest.raises(ValueError, match=re.escape(f"{copy / 'config.json'} does not match")):
        WAMPolicy.from_pretrained(copy)
