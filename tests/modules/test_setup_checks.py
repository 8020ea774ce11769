"""Bad inputs are refused at setup, before the first step, each by one line naming the config field and the fix."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest
import torch

from vjepa_wam.models.config import WAMConfig

JOINT = "configs/tiny/joint.yaml"
PRETRAIN = "configs/tiny/pretrain.yaml"
PLAIN_DATA = ("--data", "vjepa_wam.data.datamodules.JointDataModule")  # no self-building dataset


@pytest.fixture
def refused(run_fit):
    """``refused(exc, pattern, config, root, runs, *extra)``: the CLI raises ``exc`` matching ``pattern`` before any
    training step (no step frame in the traceback, no checkpoint written); returns the message."""

    def check(exc: type[Exception], pattern: str, config: str, root: Path, runs: Path, *extra: str) -> str:
        with pytest.raises(exc, match=pattern) as info:
            run_fit(config, root, runs, *extra)
        frames = [entry.name for entry in info.traceback]
        assert "training_step" not in frames and "_step" not in frames, frames
        assert not list(runs.glob("*/version_*/checkpoints/*.ckpt"))
        return str(info.value)

    return check


@pytest.fixture
def root(tiny_root, tmp_path):
    """A private copy of the prepared tiny dataset (tests here add caches to it)."""
    shutil.copytree(tiny_root, tmp_path / "data" / "root")
    return tmp_path / "data" / "root"


def _weights(path: Path, seed: int = 0, rename: bool = False) -> Path:
    from data_prep.testing import write_encoder_weights

    return write_encoder_weights(path, "vjepa2_1_tiny", seed=seed, rename_key=rename)


def test_a_negative_loss_weight_is_refused(refused, tiny_root, tmp_path):
    refused(ValueError, r"model.init_args.lambda_future -1.0: expected a finite number >= 0 \(a loss weight", JOINT,
            tiny_root, tmp_path / "runs", "--model.init_args.lambda_future", "-1")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -0.5])
def test_a_non_finite_loss_weight_is_refused(value):
    from vjepa_wam.modules import WorldActionTraining

    with pytest.raises(ValueError, match=r"model.init_args.lambda_future .*: expected a finite number >= 0 \(a loss"):
        WorldActionTraining(wam=WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text"), lambda_future=value)


def test_a_model_chunk_longer_than_the_cached_one_names_the_field(refused, tiny_root, tmp_path):
    msg = refused(ValueError, r"model.init_args.wam.chunk 32 is longer than the cached chunk 16: set "
                  r"--model.init_args.wam.chunk 16, or rebuild it with `vjepa-wam-prep latents .* --config ",
                  JOINT, tiny_root, tmp_path / "runs", "--model.init_args.wam.chunk", "32")
    assert "action_expert" not in msg


@pytest.mark.integration
def test_a_model_only_encoder_swap_is_followed_by_the_data(run_fit, root, tmp_path):
    run = run_fit(JOINT, root, tmp_path / "runs", "--model.init_args.wam.encoder", "vjepa2_tiny",
                  "--trainer.max_steps", "1")
    assert run.datamodule.wam.encoder == "vjepa2_tiny" and run.model.wam.encoder == "vjepa2_tiny"
    assert run.datamodule.latent_directory().name.startswith("vjepa2_tiny-")  # its own cache, built on first use
    saved = torch.load(run.trainer.checkpoint_callback.last_model_path, map_location="cpu", weights_only=False)
    assert saved["vjepa_wam"]["encoder"]["name"] == "vjepa2_tiny"


def test_a_model_only_encoder_swap_without_its_cache_is_refused(refused, tiny_root, tmp_path):
    refused(ValueError, r"model.init_args.wam.encoder 'vjepa2_tiny': no latent cache .*caches found were built by "
            r"\{'vjepa2_1_tiny-.*': 'vjepa2_1_tiny'\}: set --model.init_args.wam.encoder to a cached encoder, or build",
            JOINT, tiny_root, tmp_path / "runs", *PLAIN_DATA, "--model.init_args.wam.encoder", "vjepa2_tiny")


def test_an_encoder_of_another_width_is_refused_before_any_matmul(refused, tiny_root, tmp_path):
    msg = refused(ValueError, r"model.init_args.wam.encoder 'dinov2_tiny'", JOINT, tiny_root, tmp_path / "runs",
                  *PLAIN_DATA, "--model.init_args.wam.encoder", "dinov2_tiny")
    assert "mat1 and mat2" not in msg


def test_a_data_section_value_that_contradicts_the_model_is_refused(refused, tiny_root, tmp_path):
    refused(ValueError, r"the command line: data.init_args.encoder: the data section follows the model's settings "
            r"\(model.init_args.wam, linked\): set model.init_args.wam.encoder instead, and drop "
            r"data.init_args.encoder",
            JOINT, tiny_root, tmp_path / "runs", "--data.init_args.encoder", "vjepa2_tiny")


def test_model_views_in_another_order_than_the_cache_are_refused(refused, tiny_root, tmp_path):
    refused(ValueError, r"model.init_args.wam.views \['wrist', 'agentview'\]: the cache holds the views in the "
            r"order \['agentview', 'wrist'\]", JOINT, tiny_root, tmp_path / "runs", *PLAIN_DATA,
            "--model.init_args.wam.views", "[wrist, agentview]")


@pytest.mark.integration
def test_online_data_follows_the_model_view_order(run_fit, tiny_root, tmp_path):
    run = run_fit(PRETRAIN, tiny_root, tmp_path / "runs", "--model.init_args.wam.views", "[wrist, agentview]",
                  "--trainer.max_steps", "1")
    assert run.datamodule.views == run.model.views == ["wrist", "agentview"]


@pytest.mark.parametrize("field, value, pattern", [
    ("state_dim", "9", r"model.init_args.wam.state_dim 9 but the dataset's state is 8-d .*: set .*state_dim 8"),
    ("action_dim", "6", r"model.init_args.wam.action_dim 6 but the dataset's actions are 7-d .*: set .*action_dim 7"),
    ("future_tubelets", "3", r"model.init_args.wam.future_tubelets 3 but data.init_args.clip_offsets .* give 4: set .*4"),  # noqa: E501
])
def test_widths_that_differ_from_the_dataset_are_refused(refused, tiny_root, tmp_path, field, value, pattern):
    refused(ValueError, pattern, JOINT, tiny_root, tmp_path / "runs", f"--model.init_args.wam.{field}", value)


def test_a_missing_dataset_root_checks_the_manifest_first(refused, tmp_path):
    missing = tmp_path / "nowhere" / "libero"
    msg = refused(FileNotFoundError, r"data.init_args.root .*nowhere/libero does not exist: convert a dataset into "
                  r"it first \(`vjepa-wam-prep libero-hdf5 --src DIR --out", JOINT, missing, tmp_path / "runs",
                  *PLAIN_DATA)
    assert "stats.json" not in msg


def test_renamed_encoder_weights_are_refused_at_setup_online(refused, tiny_root, tmp_path):
    bad = _weights(tmp_path / "w" / "renamed.pt", rename=True)
    refused(ValueError, r"model.init_args.wam.encoder_weights .*renamed.pt \(vjepa2_1_tiny\): .*weights do not match",
            PRETRAIN, tiny_root, tmp_path / "runs", "--model.init_args.wam.encoder_weights", str(bad))


@pytest.mark.integration
def test_latent_cache_identity_is_the_weights_content(run_fit, refused, root, tmp_path):
    from data_prep.latents import write_latents
    from vjepa_wam.data.samples import SampleSpec

    good = _weights(tmp_path / "w" / "enc.pt")
    write_latents(root, "vjepa2_1_tiny", weights=str(good), device="cpu", spec=SampleSpec(chunk=16, decision_stride=4))
    moved = tmp_path / "elsewhere" / "same.pt"
    moved.parent.mkdir()
    shutil.copy(good, moved)
    run = run_fit(JOINT, root, tmp_path / "runs", *PLAIN_DATA, "--model.init_args.wam.encoder_weights", str(moved),
                  "--trainer.max_steps", "1")  # another path, the same bytes: the same encoder
    saved = torch.load(run.trainer.checkpoint_callback.last_model_path, map_location="cpu", weights_only=False)
    digest = run.datamodule.expected_encoder_identity()["weights_sha256"]
    assert saved["vjepa_wam"]["encoder"]["weights_sha256"] == digest
    bad = _weights(tmp_path / "w" / "renamed.pt", rename=True)
    refused(ValueError, r"model.init_args.wam.encoder_weights .*renamed.pt \(vjepa2_1_tiny\): .*weights do not match",
            JOINT, root, tmp_path / "runs2", *PLAIN_DATA, "--model.init_args.wam.encoder_weights", str(bad))
    _weights(good, seed=1)  # replaced in place: the same path, other weights
    refused(ValueError, r"latent cache .* was built by encoder .*'weights_sha256': '[0-9a-f]{64}'.* but the model "
            r"uses", JOINT, root, tmp_path / "runs3", *PLAIN_DATA, "--model.init_args.wam.encoder_weights", str(good))


def test_latents_of_another_width_are_refused_by_their_recorded_shape(refused, root, tmp_path):
    import json

    (manifest_path,) = root.glob("latents/vjepa2_1_tiny-*/manifest.json")
    manifest = json.loads(manifest_path.read_text())
    manifest["shapes"]["context"][-1] = 32  # as a foreign cache of a 32-wide encoder would record
    manifest_path.write_text(json.dumps(manifest))
    refused(ValueError, r"latent cache .* holds context latents \[128, 32\] but model.init_args.wam.encoder "
            r"'vjepa2_1_tiny' .* gives \[128, 64\]: rebuild the cache", JOINT, root, tmp_path / "runs", *PLAIN_DATA)


@pytest.mark.integration
def test_outside_the_cli_the_module_compares_what_the_links_would_set(tiny_root):
    import lightning as L

    from vjepa_wam.data.datamodules import JointDataModule
    from vjepa_wam.modules import WorldActionTraining

    from vjepa_wam.models.config import WAMConfig

    wam = WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=16, views=["wrist", "agentview"])
    model = WorldActionTraining(wam=wam)
    trainer = L.Trainer(accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)
    other = JointDataModule(root=str(tiny_root), latents="online", wam=dataclasses.replace(wam, encoder="vjepa2_tiny"),
                            decision_stride=4, batch_size=2, num_workers=0)
    with pytest.raises(ValueError, match=r"data.init_args.wam differs from model.init_args.wam in \['encoder'\]: "
                                         r"the data section follows the model section"):
        trainer.fit(model, datamodule=other)
    assert trainer.global_step == 0
