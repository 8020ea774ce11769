"""The console prints a bad input's one-line error and exits 2, before any work starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from vjepa_wam.cli import main

REPO = Path(__file__).resolve().parents[2]


def test_a_negative_loss_weight_is_one_line_and_exit_2(capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("VJEPA_WAM_TRACEBACK", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(REPO / "configs/tiny/joint.yaml"), "--model.init_args.lambda_future", "-1"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "vjepa-wam: error: model.init_args.lambda_future -1.0: expected a finite number >= 0 (a loss weight" in err
    assert "Traceback" not in err
    assert not (tmp_path / "data").exists()  # refused before the dataset was written


def test_the_traceback_on_request(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("VJEPA_WAM_TRACEBACK", "1")
    with pytest.raises(ValueError, match="lambda_future"):
        main(["fit", "--config", str(REPO / "configs/tiny/joint.yaml"), "--model.init_args.lambda_future", "-1"])


def test_a_checkpoint_with_the_model_settings_flat_is_refused_by_name():
    from vjepa_wam.cli import check_checkpoint_layout

    old = {"hyper_parameters": {"encoder": "vjepa2_1_tiny_p16", "chunk": 16, "action_dim": 7, "lr": 1e-3}}
    with pytest.raises(ValueError, match=r"last\.ckpt: written by an older vjepa_wam.*\(encoder, action_dim, chunk"
                                         r".*model\.init_args\.wam"):
        check_checkpoint_layout("runs/last.ckpt", old)
    check_checkpoint_layout("runs/last.ckpt", {"hyper_parameters": {"wam": {"encoder": "x"}, "lr": 1e-3}})
    check_checkpoint_layout("runs/last.ckpt", {})
