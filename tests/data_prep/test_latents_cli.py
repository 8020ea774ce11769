"""``vjepa-wam-prep latents`` takes the encoder, its weights and input size, the views and the chunk from the model
config (``--config`` training files or ``--ckpt``), never from flags of its own."""

from __future__ import annotations

import json

import pytest
import torch

from data_prep.cli import main
from data_prep.testing import write_model_config
from vjepa_wam.data import latent_cache as lc
from vjepa_wam.models.config import WAMConfig


@pytest.fixture
def root(converted_root):
    return converted_root


def _cache(root):
    (directory,) = (root / "latents").iterdir()
    return directory, lc.load_latent_manifest(directory)


def test_config_files_give_encoder_size_views_and_chunk(root, tmp_path):
    base = write_model_config(tmp_path / "base.yaml", encoder="vjepa2_tiny", chunk=8, views=["agentview", "wrist"])
    # the later file wins, as with `vjepa-wam fit --config a --config b`
    over = write_model_config(tmp_path / "over.yaml", encoder="vjepa2_1_tiny", image_size=32, chunk=3,
                              views=["wrist"])  # fmt: skip
    argv = ["latents", "--root", str(root), "--config", str(base), "--config", str(over), "--device", "cpu",
            "--stride", "4"]  # fmt: skip
    assert main(argv) == 0
    directory, manifest = _cache(root)
    wam = WAMConfig(encoder="vjepa2_1_tiny", image_size=32)
    assert directory.name == f"vjepa2_1_tiny-{wam.encoder_contract().key()}-bf16"
    default_size = WAMConfig(encoder="vjepa2_1_tiny").encoder_contract().key()
    assert manifest["encoder"]["key"] == wam.encoder_contract().key() != default_size
    assert manifest["spec"]["chunk"] == 3 and manifest["views"] == ["wrist"]
    grid = wam.encoder_contract().grid  # 32 px / 8 px patches: 4 x 4 tokens per view and tubelet
    assert manifest["shapes"]["context"] == [grid[0] * grid[1], 64]


def test_a_checkpoint_gives_the_model_config_it_records(root, tmp_path):
    wam = WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=5, views=["agentview"])
    ckpt = tmp_path / "last.ckpt"
    torch.save({"state_dict": {}, "vjepa_wam": {"stage": "world_action", "wam": wam.to_dict()}}, ckpt)
    assert main(["latents", "--root", str(root), "--ckpt", str(ckpt), "--device", "cpu", "--stride", "4"]) == 0
    directory, manifest = _cache(root)
    assert directory.name.startswith("vjepa2_1_tiny-")
    assert manifest["spec"]["chunk"] == 5 and manifest["views"] == ["agentview"]


def test_a_checkpoint_that_is_none_is_one_error(root, tmp_path, capsys):
    bad = tmp_path / "notes.ckpt"
    bad.write_text("not a checkpoint")
    assert main(["latents", "--root", str(root), "--ckpt", str(bad), "--device", "cpu"]) == 1
    err = capsys.readouterr().err
    assert f"--ckpt {bad}: a text file" in err and "Traceback" not in err
    assert not (root / "latents").exists()


@pytest.mark.parametrize(
    ("flag", "field"),
    [("--encoder", "encoder"), ("--weights", "encoder_weights"), ("--image-size", "image_size"),
     ("--chunk", "chunk"), ("--views", "views")],
)  # fmt: skip
def test_the_replaced_flags_name_their_replacement(root, tmp_path, capsys, flag, field):
    config = write_model_config(tmp_path / "model.yaml", encoder="vjepa2_1_tiny")
    with pytest.raises(SystemExit) as exit_:
        main(["latents", "--root", str(root), "--config", str(config), flag, "x"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"{flag} was replaced by --config/--ckpt: the {field.replace('_', ' ')} is the model config's " \
           f"model.init_args.wam.{field}" in err  # fmt: skip
    assert not (root / "latents").exists()


@pytest.mark.parametrize("which", ["neither", "both"])
def test_exactly_one_model_source(root, tmp_path, capsys, which):
    config = write_model_config(tmp_path / "model.yaml", encoder="vjepa2_1_tiny")
    extra = {"neither": [], "both": ["--config", str(config), "--ckpt", str(tmp_path / "x.ckpt")]}[which]
    with pytest.raises(SystemExit) as exit_:
        main(["latents", "--root", str(root), *extra])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--config" in err and "--ckpt" in err
    assert json.loads((root / "manifest.json").read_text())  # the dataset is untouched
    assert not (root / "latents").exists()
