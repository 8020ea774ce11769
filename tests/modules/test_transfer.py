"""Predictor transfer across embodiments: a DROID-layout predictor (8-d state, two views) initializes GR1-layout
(29-d state, one view) and real-robot-layout (16-d state, four views) runs; embodiment tensors start fresh."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vjepa_wam.modules import PredictorPretraining, WorldActionTraining

TINY = {"encoder": "vjepa2_1_tiny", "text_encoder": "tiny_text",
        "predictor": {"depth": 2, "dim": 64, "heads": 4, "head_dim": 16, "mlp_ratio": 2.0, "cond_heads": 4}}
EXPERT = {"depth": 2, "dim": 32, "heads": 4, "head_dim": 16, "cond_heads": 2, "mlp_hidden": 64, "time_embed_dim": 32}
DROID_VIEWS = ["exterior_1_left", "wrist_left"]
REAL_VIEWS = ["head", "left_wrist", "right_wrist", "third_person"]
STATE_TENSORS = "condition.state."  # the state projection of the condition sequence (LayerNorm + Linear)


def _wam(**fields):
    from vjepa_wam.models.config import WAMConfig

    return WAMConfig(**TINY, **fields)


@pytest.fixture(scope="module")
def droid_ckpt(tmp_path_factory) -> tuple[Path, dict]:
    """A predictor-pretraining checkpoint of the DROID layout, written as Lightning does (state dict + identity)."""
    torch.manual_seed(0)
    module = PredictorPretraining(wam=_wam(views=DROID_VIEWS, state_dim=8))
    path = tmp_path_factory.mktemp("droid") / "pretrain.ckpt"
    torch.save({"state_dict": module.state_dict(), "vjepa_wam": module.identity()}, path)
    return path, {k.removeprefix("predictor."): v for k, v in module.state_dict().items()}


def _downstream(state_dim: int, views: list[str], **extra) -> WorldActionTraining:
    from vjepa_wam.models.action_expert import ActionExpertConfig

    torch.manual_seed(1)
    return WorldActionTraining(wam=_wam(views=views, state_dim=state_dim, action_dim=state_dim, chunk=16,
                                        expert=ActionExpertConfig(**EXPERT)), **extra)


def test_gr1_layout_reinitializes_the_state_projection_and_the_view(droid_ckpt):
    path, source = droid_ckpt
    module = _downstream(29, ["ego_view"])
    fresh = {k: v.clone() for k, v in module.model.predictor.state_dict().items()}
    report = module.init_predictor_from(str(path))
    state_keys = sorted(k for k in fresh if k.startswith(STATE_TENSORS))
    assert state_keys and set(state_keys) | {"view_embed[ego_view]"} == set(report["reinitialized"])
    assert report["views"] == [] and report["fresh_views"] == ["ego_view"]
    loaded = module.model.predictor.state_dict()
    for k in state_keys + ["view_embed"]:
        torch.testing.assert_close(loaded[k], fresh[k], rtol=0, atol=0)
    assert loaded["condition.state.1.weight"].shape == (64, 29)
    for k in report["transferred"]:
        torch.testing.assert_close(loaded[k], source[k], rtol=0, atol=0)
    assert "condition.text.1.weight" in report["transferred"] and "blocks.1.qkv.weight" in report["transferred"]
    assert "state projection re-initialized (8-d -> 29-d)" in module.transfer_report["message"]


def test_real_layout_maps_two_cameras_and_starts_two_fresh(droid_ckpt):
    path, source = droid_ckpt
    module = _downstream(16, REAL_VIEWS, view_map={"head": "exterior_1_left", "left_wrist": "wrist_left"})
    fresh_rows = module.model.predictor.view_embed.detach().clone()
    report = module.init_predictor_from(str(path))
    assert report["views"] == ["head<-exterior_1_left", "left_wrist<-wrist_left"]
    assert report["fresh_views"] == ["right_wrist", "third_person"]
    rows = module.model.predictor.view_embed.detach()
    torch.testing.assert_close(rows[:2], source["view_embed"], rtol=0, atol=0)
    torch.testing.assert_close(rows[2:], fresh_rows[2:], rtol=0, atol=0)
    assert {"view_embed[right_wrist]", "view_embed[third_person]"} <= set(report["reinitialized"])


def test_matching_shapes_with_other_meanings_are_reinitialized_on_request(droid_ckpt):
    path, source = droid_ckpt
    same = _downstream(8, DROID_VIEWS)
    report = same.init_predictor_from(str(path))
    assert report["reinitialized"] == [] and report["views"] == ["exterior_1_left<-exterior_1_left",
                                                                 "wrist_left<-wrist_left"]
    other = _downstream(8, DROID_VIEWS, reinit_embodiment=True, view_map={"wrist_left": "wrist_left"})
    fresh = {k: v.clone() for k, v in other.model.predictor.state_dict().items()}
    report = other.init_predictor_from(str(path))
    state_keys = [k for k in fresh if k.startswith(STATE_TENSORS)]
    assert set(report["reinitialized"]) == set(state_keys) | {"view_embed[exterior_1_left]"}
    loaded = other.model.predictor.state_dict()
    for k in state_keys:
        torch.testing.assert_close(loaded[k], fresh[k], rtol=0, atol=0)
    assert not torch.equal(loaded["condition.state.1.weight"], source["condition.state.1.weight"])
    torch.testing.assert_close(loaded["view_embed"][1], source["view_embed"][1], rtol=0, atol=0)  # named: kept


def _lerobot_root(tmp: Path, name: str, **spec) -> Path:
    from data_prep.lerobot import LeRobotSource
    from data_prep.shards import write_dataset
    from data_prep.stats import compute_stats
    from data_prep.testing import LeRobotSpec, write_lerobot_dataset
    from data_prep.text import write_text_cache

    preset = spec.pop("preset", None)
    src = write_lerobot_dataset(tmp / f"{name}_src", LeRobotSpec(**spec))
    root = tmp / name
    write_dataset(LeRobotSource(src, preset=preset), root, shard_size=1)
    compute_stats(root)
    write_text_cache(root, "tiny_text", device="cpu")
    return root


@pytest.mark.integration
def test_droid_pretraining_initializes_gr1_and_real_robot_runs(run_fit, tmp_path):
    from data_prep.testing import GR1_MODALITY

    droid = _lerobot_root(tmp_path, "droid", version="v3.0", n_episodes=2, T=30, fps=15.0, action_dim=8,
                          droid_instructions=True, preset="droid",
                          image_keys=tuple(f"observation.images.{k}" for k in
                                           ("exterior_1_left", "exterior_2_left", "wrist_left")))
    pre = run_fit("configs/tiny/pretrain.yaml", droid, tmp_path / "runs", "--data",
                  "vjepa_wam.data.datamodules.PretrainDataModule", "--model.init_args.wam.views", str(DROID_VIEWS))
    ckpt = pre.trainer.checkpoint_callback.last_model_path
    pretrained = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    joint = ["--data", "vjepa_wam.data.datamodules.JointDataModule", "--data.init_args.latents", "online",
             "--ckpt_path", ckpt, "--trainer.max_steps", "2", "--model.init_args.optimizer.init_args.lr", "0.0"]
    gr1 = _lerobot_root(tmp_path, "gr1", n_episodes=2, T=30, image_keys=("observation.images.ego_view",),
                        state_dim=44, action_dim=44, modality=GR1_MODALITY, preset="gr1")
    run = run_fit("configs/tiny/joint.yaml", gr1, tmp_path / "runs", *joint, "--model.init_args.wam.views", "[ego_view]",  # noqa: E501
                  "--model.init_args.wam.state_dim", "29", "--model.init_args.wam.action_dim", "29",
                  "--model.init_args.wam.future_tubelets", "2", "--data.init_args.clip_offsets", "[-4, 0, 4, 8, 12, 16]",  # noqa: E501
                  "--data.init_args.normalization", "minmax")
    real = _lerobot_root(tmp_path, "real", n_episodes=2, T=40, state_dim=16, action_dim=16,
                         image_keys=tuple(f"observation.images.{k}" for k in REAL_VIEWS))
    run_real = run_fit("configs/tiny/joint.yaml", real, tmp_path / "runs", *joint, "--model.init_args.wam.views",
                       str(REAL_VIEWS), "--model.init_args.wam.state_dim", "16", "--model.init_args.wam.action_dim", "16",  # noqa: E501
                       "--model.init_args.wam.chunk", "32", "--model.init_args.view_map",
                       "{head: exterior_1_left, left_wrist: wrist_left}")
    for result, fresh_views in ((run, ["ego_view"]), (run_real, ["right_wrist", "third_person"])):
        assert result.trainer.global_step == 2
        report = result.model.transfer_report
        assert report["fresh_views"] == fresh_views and "condition.state.1.weight" in report["reinitialized"]
        predictor = result.model.model.predictor.state_dict()
        for k in report["transferred"]:  # lr 0: the transferred tensors leave the run as they came
            torch.testing.assert_close(predictor[k], pretrained[f"predictor.{k}"], rtol=0, atol=0)
    assert run_real.model.model.expert.chunk == 32 and run_real.datamodule.spec.chunk == 32
