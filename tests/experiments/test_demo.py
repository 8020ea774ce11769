"""The embedded default and the sweep drivers at a reduced size, through the project's own commands."""

from __future__ import annotations

import csv
import json

import pytest

from experiments import demo, sweep

pytestmark = pytest.mark.integration  # the demo pipeline and the sweep drivers, through subprocesses


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo") / "data"
    log: list[dict] = []
    demo.prepare_data(root, root.parent / "raw", episodes=6, log=log)
    assert (root / "manifest.json").is_file() and (root / "stats.json").is_file()
    assert json.loads((root / "manifest.json").read_text())["shuffle_seed"] is None  # the files' order (README)
    return root


@pytest.fixture(scope="module")
def demo_run(demo_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_run") / "out"
    summary = demo.main(["--data", str(demo_data), "--out", str(out), "--episodes", "6", "--max-steps", "3",
                         "--eval-episodes", "1"])
    return out, summary


def test_demo_pipeline_writes_a_valid_eval_json(demo_run):
    out, summary = demo_run
    written = json.loads((out / "eval.json").read_text())
    assert written == summary
    assert written["episodes"] == 2 and 0.0 <= written["success_rate"] <= 1.0
    assert set(written["per_instruction"]) == {"reach the red cube", "reach the green cube"}
    assert written["seconds"] > 0 and not written["blind"]
    commands = [s["cmd"] for s in written["steps"]]
    assert any(" fit " in c for c in commands) and any(" validate " in c for c in commands)


def test_the_trained_policy_draws_the_same_noise_for_an_episode_in_any_batch(demo_run):
    import numpy as np

    from vjepa_wam.modules.world_action_training import load_rollout_policy
    from vjepa_wam.sim.base import PolicyRequest

    (checkpoint,) = (demo_run[0] / "runs").glob("demo/version_0/checkpoints/last.ckpt")
    rng = np.random.default_rng(0)

    def request(episode_id: str, instruction: str) -> PolicyRequest:
        frames = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
        return PolicyRequest({"agentview": frames}, rng.normal(size=8).astype(np.float32), instruction, episode_id)

    a, b = request("demo/red/1000000", "reach the red cube"), request("demo/green/1000001", "reach the green cube")
    first = load_rollout_policy(str(checkpoint)).act([a, b])
    swapped = load_rollout_policy(str(checkpoint)).act([b, a])
    np.testing.assert_allclose(first[0], swapped[1], atol=1e-5)
    np.testing.assert_allclose(first[1], swapped[0], atol=1e-5)
    (reseeded,) = load_rollout_policy(str(checkpoint), noise_seed=1).act([a])
    assert np.abs(reseeded - first[0]).max() > 1e-3  # another noise seed re-rolls the episode


def test_demonstrations_of_another_task_layout_are_refused(demo_data, tmp_path):
    from vjepa_wam.sim.demo import task_layout

    recorded = json.loads((demo_data.parent / "raw" / "demo_gen.json").read_text())
    assert recorded["task"] == task_layout()
    raw, root = tmp_path / "raw", tmp_path / "data"
    raw.mkdir()
    stale = {**recorded, "task": {**recorded["task"], "cell_y": [-0.1, 0.0, 0.1]}}
    (raw / "demo_gen.json").write_text(json.dumps(stale))
    with pytest.raises(ValueError, match=r"demo_gen.json.*cell_y: recorded \[-0.1, 0.0, 0.1\]"):
        demo.prepare_data(root, raw, episodes=6, log=[])
    old = {k: v for k, v in recorded.items() if k != "task"}
    (raw / "demo_gen.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="no task layout recorded"):
        demo.prepare_data(root, raw, episodes=6, log=[])
    assert json.loads((raw / "demo_gen.json").read_text()) == old and not root.exists()  # nothing touched


def test_encoder_sweep_writes_both_tables_and_resumes(demo_data, tmp_path):
    # a sweep interrupted after its first row: that row is on disk (written as the sweep writes one), the second is
    # run now; one encoder through latents, fit and validate (each about 90 s here) instead of two
    done = {"encoder": "vjepa2_1_tiny", "family": "vjepa2_1", "frozen_params_M": "0.5", "latent_dim": "96",
            "success_demo": "0.5", "episodes": "2", "final_future_loss": "0.25", "train_seconds": "12.0"}
    sweep.write_rows(tmp_path / "encoder_sweep.csv", [done], sweep.ENCODER_COLUMNS)
    argv = ["encoders", "--encoders", "vjepa2_1_tiny", "dinov2_tiny", "--out", str(tmp_path), "--data", str(demo_data),
            "--max-steps", "2", "--eval-episodes", "1"]
    rows = sweep.main(argv)
    assert [r["encoder"] for r in rows] == ["vjepa2_1_tiny", "dinov2_tiny"]
    assert not (tmp_path / "encoder_sweep" / "vjepa2_1_tiny").exists()  # the finished row was not re-run
    table = list(csv.DictReader((tmp_path / "encoder_sweep.csv").open()))
    assert table[0] == done
    assert [r["family"] for r in table] == ["vjepa2_1", "dinov2"] and all(r["final_future_loss"] for r in table)
    assert float(table[1]["frozen_params_M"]) > 0 and 0.0 <= float(table[1]["success_demo"]) <= 1.0
    md = (tmp_path / "encoder_sweep.md").read_text().splitlines()
    assert sum(line.startswith("| vjepa2_1_tiny") or line.startswith("| dinov2_tiny") for line in md) == 2
    mtime = (tmp_path / "encoder_sweep.csv").stat().st_mtime
    again = sweep.main(argv)  # finished rows are skipped: nothing re-run, nothing rewritten
    assert [r["encoder"] for r in again] == ["vjepa2_1_tiny", "dinov2_tiny"]
    assert (tmp_path / "encoder_sweep.csv").stat().st_mtime == mtime


def test_an_interrupted_fit_is_resumed_not_taken_as_trained(tmp_path, monkeypatch):
    ckpt = tmp_path / "runs" / "demo" / "version_0" / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    steps, commands = {ckpt: 330}, []  # an epoch-end checkpoint of a fit killed before its 2,200 steps

    def fake_run(cmd, log):
        commands.append(cmd)
        if cmd[1] == "fit":
            steps[ckpt] = 2200
        else:
            rollouts = tmp_path / "runs" / "demo" / "version_0" / "rollouts" / "0"
            rollouts.mkdir(parents=True, exist_ok=True)
            (rollouts / "episodes.jsonl").write_text(json.dumps({"episode": 0, "success": True}) + "\n")

    monkeypatch.setattr(demo, "run", fake_run)
    monkeypatch.setattr(demo, "_checkpoint_step", lambda path: steps[path])
    monkeypatch.setattr("vjepa_wam.sim.evaluate.read_results",
                        lambda path: [json.loads(x) for x in path.read_text().splitlines()])
    demo.train_and_evaluate(tmp_path / "data", tmp_path, [], max_steps=2200)
    fit, validate = commands
    assert fit[1] == "fit" and fit[fit.index("--ckpt_path") + 1] == str(ckpt) and validate[1] == "validate"
    commands.clear()
    demo.train_and_evaluate(tmp_path / "data", tmp_path, [], max_steps=2200)
    assert [c[1] for c in commands] == ["validate"]  # a finished fit is not run again
