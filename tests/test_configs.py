"""Every shipped YAML parses through the real CLI (fragments composed onto the reference config)."""

from __future__ import annotations

from pathlib import Path

import pytest

from vjepa_wam.cli import run_cli as main

REPO = Path(__file__).resolve().parents[1]
TINY_FRAGMENTS = ["configs/tiny/libero_rollout.yaml"]
LIBERO_FRAGMENTS = ["configs/libero_cpu.yaml"]  # top-level, but composed onto configs/libero.yaml
TINY = sorted(str(p.relative_to(REPO)) for p in (REPO / "configs/tiny").glob("*.yaml"))
FULL = sorted(
    str(p.relative_to(REPO)) for d in ("", "encoder_pretrain") for p in (REPO / "configs" / d).glob("*.yaml")
    if str(p.relative_to(REPO)) not in LIBERO_FRAGMENTS
) + [name for name in TINY if name not in TINY_FRAGMENTS]
FRAGMENTS = sorted(
    str(p.relative_to(REPO))
    for d in ("trainer", "ablations", "encoders")
    for p in (REPO / "configs" / d).glob("*.yaml")
) + LIBERO_FRAGMENTS


def _print_config(capsys, *configs: str) -> str:
    argv = ["fit"] + [a for c in configs for a in ("--config", str(REPO / c))] + ["--print_config"]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code in (0, None)
    return capsys.readouterr().out


@pytest.mark.parametrize("config", FULL)
def test_reference_config_parses(capsys, config):
    out = _print_config(capsys, config)
    if config.startswith("configs/encoder_pretrain/"):  # the encoder-pretraining study's stage and corpus
        assert "class_path: experiments.pretraining.module.EncoderPretraining" in out
        assert "class_path: experiments.pretraining.corpus.VideoCorpusDataModule" in out
        return
    assert "class_path: vjepa_wam.modules." in out
    # the tiny configs' datamodule writes its own dataset with the converter tools (data_prep.testing)
    assert "class_path: vjepa_wam.data." in out or "class_path: data_prep.testing.TinySyntheticDataModule" in out


@pytest.mark.parametrize("fragment", FRAGMENTS)
def test_fragment_composes_with_libero(capsys, fragment):
    out = _print_config(capsys, "configs/libero.yaml", fragment)
    assert "vjepa_wam.modules.WorldActionTraining" in out


@pytest.mark.parametrize("fragment", TINY_FRAGMENTS)
def test_tiny_fragment_composes_with_tiny_joint(capsys, fragment):
    out = _print_config(capsys, "configs/tiny/joint.yaml", fragment)
    assert "vjepa_wam.callbacks.RolloutEvaluation" in out


def test_no_absolute_paths_in_configs():
    for p in (REPO / "configs").rglob("*.yaml"):
        for line in p.read_text().splitlines():
            value = line.split("#")[0]
            assert ": /" not in value and "- /" not in value, f"{p}: {line}"


def test_make_demo_caches_the_latents_of_the_demo_configs_encoder():
    import yaml

    from experiments import demo

    cfg = yaml.safe_load((REPO / "configs/demo.yaml").read_text())
    wam = cfg["model"]["init_args"]["wam"]
    assert (wam["encoder"], int(wam["chunk"])) == (demo.ENCODER, demo.WAM.chunk)
    assert "wam" not in cfg["data"]["init_args"]


def test_shipped_configs_set_the_model_settings_in_the_model_section_only():
    """The data section follows ``model.init_args.wam`` by argument link: one place per fact; no config keeps a model
    field flat (the layout before ``wam``)."""
    import yaml

    from vjepa_wam.cli import check_config_layout

    for path in sorted((REPO / "configs").rglob("*.yaml")):
        check_config_layout(yaml.safe_load(path.read_text()) or {}, str(path))


def test_an_old_flat_model_key_is_refused_naming_the_new_one(tmp_path):
    from vjepa_wam.cli import check_argument_layout

    with pytest.raises(ValueError, match=r"model.init_args.chunk is no longer a key: the model's settings live in "
                                         r"model.init_args.wam \(write model.init_args.wam.chunk\)"):
        check_argument_layout(["fit", "--config", str(REPO / "configs/tiny/joint.yaml"), "--model.init_args.chunk", "8"])  # noqa: E501
    old = tmp_path / "old.yaml"
    old.write_text("model:\n  class_path: vjepa_wam.modules.WorldActionTraining\n  init_args: {encoder: x, views: [a]}\n")  # noqa: E501
    with pytest.raises(ValueError, match=r"old.yaml: model.init_args.encoder is no longer a key: .*write "
                                         r"model.init_args.wam.encoder; also move \['views'\]"):
        check_argument_layout(["fit", "--config", str(old)])
    check_argument_layout(["fit", "--config", str(REPO / "configs/encoder_pretrain/vjepa2_tiny.yaml"),
                           "--model.init_args.encoder", "vjepa2_tiny"])  # another module's own encoder argument
