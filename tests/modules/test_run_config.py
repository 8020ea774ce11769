"""One source of truth for a run: the data section follows the model's, seeds follow ``seed_everything``, the
global batch size sets the gradient accumulation."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REPO = Path(__file__).resolve().parents[2]
JOINT = "configs/tiny/joint.yaml"
PAPER_GLOBAL_BATCH = {"libero.yaml": 128, "robocasa_gr1.yaml": 256, "realworld.yaml": 64, "pretrain_droid.yaml": 192}


@pytest.mark.integration
def test_seeds_follow_seed_everything_unless_set(run_fit, tiny_root, tmp_path):
    run = run_fit(JOINT, tiny_root, tmp_path / "a", "--seed_everything", "11", "--trainer.max_steps", "1")
    assert run.model.hparams.seed == 11 and run.datamodule.seed == 11
    run = run_fit(JOINT, tiny_root, tmp_path / "b", "--seed_everything", "11", "--model.init_args.seed", "5",
                  "--trainer.max_steps", "1")
    assert run.model.hparams.seed == 5 and run.datamodule.seed == 11


@pytest.mark.integration
def test_global_batch_size_sets_the_accumulation_and_is_logged(run_fit, tiny_root, tmp_path):
    run = run_fit(JOINT, tiny_root, tmp_path / "runs", "--data.init_args.global_batch_size", "8",
                  "--trainer.max_steps", "2")
    trainer = run.trainer
    assert trainer.accumulate_grad_batches == 4 and trainer.global_step == 2
    assert trainer.fit_loop.epoch_loop.batch_progress.total.completed == 8  # 4 batches of 2 per optimizer step
    (event,) = Path(trainer.logger.log_dir).glob("events.out.tfevents.*")
    acc = EventAccumulator(str(event), size_guidance={"tensors": 0})
    acc.Reload()
    (text,) = acc.Tensors("batch/text_summary")
    assert b"global batch 8 = 1 device(s) x 2 per device x 4 accumulated batch(es)" in text.tensor_proto.string_val[0]


@pytest.mark.parametrize("extra, pattern", [
    (("--data.init_args.global_batch_size", "7"),
     (r"data.init_args.global_batch_size 7 cannot be met with 1 device\(s\) x data.init_args.batch_size 2 = 2 samples "
      r"per step: choose a batch_size in \[1, 7\]")),
    (("--data.init_args.global_batch_size", "8", "--trainer.accumulate_grad_batches", "3"),
     r"trainer.accumulate_grad_batches 3 contradicts data.init_args.global_batch_size 8 \(1 x 2 x 4\)"),
])
def test_a_global_batch_that_cannot_be_met_is_refused(run_fit, tiny_root, tmp_path, extra, pattern):
    with pytest.raises(ValueError, match=pattern):
        run_fit(JOINT, tiny_root, tmp_path / "runs", *extra)


@pytest.mark.parametrize("world, accumulate", [(8, 1), (4, 2), (1, 8)])
def test_the_libero_global_batch_on_any_device_count(world, accumulate):
    from vjepa_wam.data.datamodules import plan_global_batch

    trainer = SimpleNamespace(world_size=world, accumulate_grad_batches=1)
    plan = plan_global_batch(128, 16, trainer)
    assert trainer.accumulate_grad_batches == plan["accumulate_grad_batches"] == accumulate
    assert world * 16 * accumulate == 128


def test_a_device_count_that_cannot_meet_the_global_batch_says_which_batch_sizes_can():
    from vjepa_wam.data.datamodules import plan_global_batch

    with pytest.raises(ValueError, match=r"global_batch_size 128 cannot be met with 3 device\(s\) x "
                                         r"data.init_args.batch_size 16 = 48 samples per step: choose a device count"):
        plan_global_batch(128, 16, SimpleNamespace(world_size=3, accumulate_grad_batches=1))
    with pytest.raises(ValueError, match=r"choose a batch_size in \[1, 2, 4, 8\]"):
        plan_global_batch(64, 16, SimpleNamespace(world_size=8, accumulate_grad_batches=1))


@pytest.mark.parametrize("name, global_batch", sorted(PAPER_GLOBAL_BATCH.items()))
def test_paper_configs_carry_the_paper_global_batch(name, global_batch):
    data = yaml.safe_load((REPO / "configs" / name).read_text())["data"]["init_args"]
    assert data["global_batch_size"] == global_batch and global_batch % (8 * data["batch_size"]) == 0
