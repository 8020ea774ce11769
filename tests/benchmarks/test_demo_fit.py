"""benchmarks/demo_fit.py reads a fit's step time from its TensorBoard events."""

from __future__ import annotations

import pytest

from benchmarks import demo_fit


def test_step_seconds_is_the_logged_wall_time_per_step_after_the_skipped_steps(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(tmp_path / "version_0"))
    for step, wall in ((24, 100.0), (49, 200.0), (74, 205.0), (99, 210.0)):  # 0.2 s a step after step 49
        writer.add_scalar("train/loss", 1.0, step, walltime=wall)
    writer.close()
    assert demo_fit.step_seconds(tmp_path, skip=49) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="fewer than two logged steps after step 99"):
        demo_fit.step_seconds(tmp_path, skip=99)
    with pytest.raises(FileNotFoundError, match="no TensorBoard events"):
        demo_fit.step_seconds(tmp_path / "empty", skip=0)
