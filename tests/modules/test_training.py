"""Both training stages through the real CLI on tiny configs (CPU): fit, transfer, exact resume, DDP, ablations."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from vjepa_wam.core import constants as K
from vjepa_wam.cli import build_module_from_config
from vjepa_wam.cli import run_cli as main

REPO = Path(__file__).resolve().parents[2]


def scalars(run_dir: Path, tag: str) -> dict[int, float]:
    (event,) = sorted(run_dir.glob("events.out.tfevents.*"))[-1:]
    acc = EventAccumulator(str(event), size_guidance={"scalars": 0})
    acc.Reload()
    return {e.step: e.value for e in acc.Scalars(tag)}


@pytest.mark.integration
def test_pretrain_then_transfer_through_ckpt_path(run_fit, tiny_root, tmp_path):
    pre = run_fit("configs/tiny/pretrain.yaml", tiny_root, tmp_path / "runs")
    ckpt = Path(pre.trainer.checkpoint_callback.last_model_path)
    assert pre.trainer.global_step == 4 and ckpt.is_file()
    pretrained = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert pretrained["vjepa_wam"]["stage"] == "predictor_pretraining"
    assert not any(k.startswith("encoder") for k in pretrained["state_dict"])  # frozen encoder never checkpointed
    # lr 0: the transferred predictor must come out of one step unchanged
    joint = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "runs", "--ckpt_path", str(ckpt),
                    "--trainer.max_steps", "1", "--model.init_args.optimizer.init_args.lr", "0.0")
    module = joint.model
    assert joint.trainer.global_step == 1  # started at step 0, fresh optimizer and schedule
    for k, v in module.model.predictor.state_dict().items():
        torch.testing.assert_close(v, pretrained["state_dict"][f"predictor.{k}"], rtol=0, atol=0)
    expert = module.model.expert
    assert all(torch.count_nonzero(b.modulation.weight) == 0 for b in expert.blocks)  # fresh adaLN-zero init
    assert module.transfer_report["views"] == ["agentview<-agentview", "wrist<-wrist"]
    saved = torch.load(joint.trainer.checkpoint_callback.last_model_path, map_location="cpu", weights_only=False)
    meta = saved["vjepa_wam"]
    assert meta["stage"] == "world_action" and meta["encoder"]["name"] == "vjepa2_1_tiny"
    assert meta["normalizer"] is not None and meta["text_encoder"]["name"] == "tiny_text"


@pytest.mark.integration
def test_a_mismatched_checkpoint_is_one_clear_error(run_fit, tiny_root, tmp_path):
    joint = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "runs", "--trainer.max_steps", "2")
    ckpt = joint.trainer.checkpoint_callback.last_model_path
    with pytest.raises(ValueError, match="cannot start a 'predictor_pretraining' run"):
        run_fit("configs/tiny/pretrain.yaml", tiny_root, tmp_path / "runs", "--ckpt_path", ckpt)


@pytest.mark.integration
@pytest.mark.parametrize(
    "ckpt, resumed_steps", [("epoch=0-step=2.ckpt", range(2, 10)), ("epoch=1-step=6.ckpt", range(6, 10))]
)
def test_interrupted_and_resumed_run_reproduces_the_losses(run_fit, tiny_root, tmp_path, ckpt, resumed_steps):
    full = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "a", "--trainer.max_steps", "10")
    ckpt_dir = Path(full.trainer.checkpoint_callback.dirpath)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        resumed = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "b", "--trainer.max_steps", "10",
                          "--ckpt_path", str(ckpt_dir / ckpt))
    assert not [w for w in caught if "dataloader is not resumable" in str(w.message)]  # its position is restored
    assert resumed.trainer.global_step == 10
    a = scalars(Path(full.trainer.logger.log_dir), f"train/{K.LOSS_TOTAL}")
    b = scalars(Path(resumed.trainer.logger.log_dir), f"train/{K.LOSS_TOTAL}")
    assert sorted(b) == list(resumed_steps)  # crosses epoch boundaries (4 batches per epoch)
    for step in b:
        assert b[step] == pytest.approx(a[step], rel=1e-6, abs=1e-7), step


@pytest.mark.integration
def test_ddp_two_cpu_processes_read_disjoint_data(tiny_root, tmp_path):
    log_dir = tmp_path / "ids"
    cmd = [sys.executable, "-m", "vjepa_wam", "fit", "--config", "configs/tiny/joint.yaml",
           "--config", "configs/trainer/ddp_cpu_2.yaml", "--data.init_args.root", str(tiny_root),
           "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
           "--trainer.callbacks+=tests.modules.sample_log.SampleIdLog",
           f"--trainer.callbacks.directory={log_dir}"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = {}
    for rank in (0, 1):
        rows = [json.loads(line) for line in (log_dir / f"rank{rank}.jsonl").read_text().splitlines()]
        assert len(rows) == 4  # every rank gets the same number of batches
        seen[rank] = {i for r in rows for i in r["ids"]}
    assert seen[0] and seen[1] and not (seen[0] & seen[1])


@pytest.mark.parametrize(
    "ablation, future_queries, lam",
    [("full", True, 1.0), ("context_only", False, 0.0), ("no_future_loss", True, 0.0)],
)
def test_ablation_switches(tiny_root, ablation, future_queries, lam):
    module = build_module_from_config(
        [str(REPO / "configs/tiny/joint.yaml"), str(REPO / f"configs/ablations/{ablation}.yaml")], device="cpu"
    )
    assert module.predictor_cfg.future_queries is future_queries and module.hparams.lambda_future == lam
    from data_prep.testing import TinySyntheticDataModule

    dm = TinySyntheticDataModule(root=str(tiny_root), latents="cached", wam=module.wam, decision_stride=4,
                                 batch_size=2, num_workers=0)
    batch = next(iter(dm.dataloader("train")))
    losses = module.model.loss(module.latents(batch), module.hparams.lambda_future)
    assert (module.model.predictor.coords_N3.shape[0] > module.geometry.context_tokens) is future_queries
    assert (losses.future_pred_BND is not None) is future_queries
    expected_total = losses.action + lam * losses.future
    torch.testing.assert_close(losses.total, expected_total)
    if ablation == "no_future_loss":
        assert losses.future > 0 and losses.total == losses.action  # still computed, weighted 0


def test_lr_multipliers_give_modules_their_own_rates(tmp_path):
    overlay = tmp_path / "lr.yaml"
    overlay.write_text("model:\n  init_args:\n    lr_multipliers: {model.expert: 2.0, model.expert.blocks.0: 0.5}\n")
    base = build_module_from_config([str(REPO / "configs/tiny/joint.yaml")], device="cpu")
    (plain,) = base.build_optimizer().param_groups
    module = build_module_from_config([str(REPO / "configs/tiny/joint.yaml"), str(overlay)], device="cpu")
    opt = module.build_optimizer()
    rate = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}
    names = dict(module.named_parameters())
    assert rate[id(names["model.predictor.context_proj.weight"])] == plain["lr"]
    assert rate[id(names["model.expert.blocks.1.qkv.weight"])] == 2.0 * plain["lr"]
    assert rate[id(names["model.expert.blocks.0.qkv.weight"])] == 0.5 * plain["lr"]  # the longest prefix wins
    assert sum(len(g["params"]) for g in opt.param_groups) == len(plain["params"])
    overlay.write_text("model:\n  init_args:\n    lr_multipliers: {model.expertt: 2.0}\n")
    bad = build_module_from_config([str(REPO / "configs/tiny/joint.yaml"), str(overlay)], device="cpu")
    with pytest.raises(ValueError, match="'model.expertt' matches no trainable parameter"):
        bad.build_optimizer()


@pytest.mark.integration
def test_validate_runs_a_libero_task_from_a_tiny_checkpoint(run_fit, tiny_root, tmp_path):
    joint = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "runs", "--trainer.max_steps", "2")
    ckpt = joint.trainer.checkpoint_callback.last_model_path
    main(["validate", "--config", str(REPO / "configs/tiny/joint.yaml"),
          "--config", str(REPO / "configs/tiny/libero_rollout.yaml"), "--data.init_args.root", str(tiny_root),
          "--data.init_args.val_root", str(tiny_root), "--trainer.logger.init_args.save_dir", str(tmp_path / "val"),
          "--ckpt_path", ckpt])
    (jsonl,) = (tmp_path / "val").glob("*/version_*/rollouts/*/episodes.jsonl")
    (record,) = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert record["suite"] == "libero_spatial" and record["steps"] == 24 and record["success"] in (True, False)
    assert record["failure_reason"] in ("max_steps", "", None)


@pytest.mark.integration
def test_the_gradient_norm_is_computed_for_the_steps_that_are_logged(run_fit, tiny_root, tmp_path, monkeypatch):
    """The logged gradient norm costs a norm per parameter: it is computed only on the steps Lightning writes, and
    written on every one of them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from vjepa_wam.modules.base import StageModule

    computed, log = [], StageModule.log

    def counting_log(self, name, *args, **kwargs):
        if name == "train/grad_norm":
            computed.append(self.global_step)
        return log(self, name, *args, **kwargs)

    monkeypatch.setattr(StageModule, "log", counting_log)
    cli = run_fit("configs/tiny/joint.yaml", tiny_root, tmp_path / "runs", "--trainer.max_steps", "6",
                  "--trainer.log_every_n_steps", "2")
    events = EventAccumulator(cli.trainer.logger.log_dir)
    events.Reload()
    steps = {tag: [s.step for s in events.Scalars(tag)] for tag in ("train/loss", "train/grad_norm")}
    assert steps["train/grad_norm"] == steps["train/loss"] == [1, 3, 5]
    assert computed == [1, 3, 5]  # before the optimizer step of steps 1, 3 and 5 only (every step: 0 to 5)
    assert all(s.value > 0 for s in events.Scalars("train/grad_norm"))
