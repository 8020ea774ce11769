"""`vjepa-wam info` and `vjepa-wam encoders`: counts of the reference configurations (meta device)."""

from __future__ import annotations

import json

import pytest

from vjepa_wam.cli import run_cli as main

PAPER = {"predictor": 0.41e9, "action_expert": 0.19e9, "trainable": 0.60e9, "encoder": 0.30e9}


def _json(capsys, argv):
    main(argv)
    return json.loads(capsys.readouterr().out)


def test_info_libero_reference_counts_match_the_paper(capsys):
    info = _json(capsys, ["info", "--config", "configs/libero.yaml", "--json"])
    for key, ref in PAPER.items():
        assert abs(info[key] - ref) / ref < 0.10, (key, info[key])
    assert info["total"] == info["trainable"] + info["encoder"]
    assert (info["context_tokens"], info["future_tokens"], info["action_tokens"]) == (392, 1568, 32)


@pytest.mark.parametrize(
    "config, tokens",
    [
        ("configs/robocasa_gr1.yaml", (196, 392, 16)),
        ("configs/realworld.yaml", (1024, 4096, 32)),
        ("configs/pretrain_droid.yaml", (512, 2048, 0)),
    ],
)
def test_info_token_counts_of_every_reference_config(capsys, config, tokens):
    info = _json(capsys, ["info", "--config", config, "--json"])
    assert (info["context_tokens"], info["future_tokens"], info["action_tokens"]) == tokens


def test_info_composes_the_context_only_ablation(capsys):
    info = _json(capsys, ["info", "--config", "configs/libero.yaml", "--config", "configs/ablations/context_only.yaml",
                          "--json"])
    assert info["future_tokens"] == 0 and info["context_tokens"] == 392


@pytest.mark.integration
def test_encoders_json_lists_the_eight_families(capsys):
    rows = _json(capsys, ["encoders", "--json"])
    names = {r["name"] for r in rows}
    for name in ["vjepa2_1_vitl16", "vjepa2_1_vitg16", "vjepa2_vitl16", "vjepa2_vitg16", "dinov2_vitl14",
                 "dinov3_vitl16", "wan2_2_vae"]:
        assert name in names
    assert any(r["family"].startswith("internvideo") for r in rows)
    assert all({"name", "family", "params", "dim"} <= set(r) for r in rows)
