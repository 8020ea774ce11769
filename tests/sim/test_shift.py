"""The demo task's distribution shifts: the unshifted task unchanged, each category changes only its part, seeded."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vjepa_wam.sim import list_episodes
from vjepa_wam.sim import shift as shifts
from vjepa_wam.sim.demo import EVAL_SEED_OFFSET, INSTRUCTIONS, TARGETS, DemoEnv
from vjepa_wam.sim.demo_shift import DISTRACTOR_CLEARANCE_M

# FINGERPRINT's frames and states as recorded (fixtures/demo_fingerprint.npz, MuJoCo 3.3.2, robosuite 1.4.0, Mesa
# llvmpipe through EGL), re-recorded on 2026-12-24 when the start became an inverse-kinematics placement and the arm
# was drawn with its collision meshes (frames sha256 57b4a1db...; before, e6b2911a..., the task as it was before the
# shift suite existed), and again that day when the expert's descent cone widened from 6 to 14 cm (3f1d193c...).
# They are compared with tolerances, not hashes: two AMD EPYC machines gave the same frames bit for bit but float32
# states that differ in their last bits.
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "demo_fingerprint.npz"
STATE_ATOL = 1e-5  # float32 states of order 1 (m, rad, gripper qpos): a few ulps (1.2e-7) of drift, 1000x below 1 px
PIXEL_MAX, PIXEL_FRACTION = 8, 0.01  # a last-bit move of a geom may flip edge pixels; more than 1% is a change
FINGERPRINT = """
import sys
import numpy as np
from vjepa_wam.sim.demo import DemoEnv, EVAL_SEED_OFFSET
env, frames, states, instructions = DemoEnv(), [], [], []
for seed in (EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + 3):
    obs = env.reset(seed=seed)
    for t in range(13):
        if obs is not None:
            frames.append(obs.images["agentview"]); states.append(obs.state); instructions.append(obs.instruction)
        if t < 12:
            obs, _ = env.step(env.expert_action(), render=(t + 1) % 4 == 0)
env.close()
np.savez(sys.argv[1], frames=np.stack(frames), states=np.stack(states), instructions=np.array(instructions))
"""
SEED = EVAL_SEED_OFFSET + 5  # a green-target scene


@pytest.mark.integration
@pytest.mark.golden
def test_unshifted_episodes_are_the_task_as_recorded(tmp_path):
    """A fresh process (a fresh simulator: its first episodes do not depend on earlier ones) reproduces the frames
    and states recorded before shifts existed, within the tolerances above."""
    out = tmp_path / "fingerprint.npz"
    run = subprocess.run(
        [sys.executable, "-c", FINGERPRINT, str(out)],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert run.returncode == 0, run.stderr[-2000:]
    got, want = np.load(out), np.load(FIXTURE)
    assert list(got["instructions"]) == [INSTRUCTIONS[TARGETS[0]]] * 4 + [INSTRUCTIONS[TARGETS[1]]] * 4
    assert got["frames"].shape == want["frames"].shape and got["frames"].dtype == np.uint8
    diff = np.abs(got["frames"].astype(int) - want["frames"].astype(int))
    assert diff.max() <= PIXEL_MAX and (diff > 0).mean() <= PIXEL_FRACTION, (diff.max(), (diff > 0).mean())
    np.testing.assert_allclose(got["states"], want["states"], rtol=0, atol=STATE_ATOL)


def observe(shift: dict | None) -> dict:
    """What one fresh environment shows at the reset of ``SEED`` (one simulator alive at a time: they share GL)."""
    env = DemoEnv(shift=shift)
    try:
        obs = env.reset(seed=SEED)
        model = env.sim.model._model
        camera = model.camera("agentview").id
        return {
            "image": obs.images["agentview"].astype(int),
            "state": obs.state,
            "instruction": obs.instruction,
            "cubes": {c: env.cube_position(c) for c in TARGETS},
            "camera": model.cam_pos[camera].copy(),
            "light": model.light_dir[0].copy(),
            "distractors": [
                env.sim.data.get_joint_qpos(b.joints[0])[:3].copy() for b in getattr(env._env, "distractors", [])
            ],
        }
    finally:
        env.close()


@pytest.fixture(scope="module")
def reference() -> dict:
    return observe(None)


def assert_same_scene_and_state(shifted: dict, reference: dict) -> None:
    np.testing.assert_array_equal(shifted["state"], reference["state"])
    for colour in TARGETS:
        np.testing.assert_array_equal(shifted["cubes"][colour], reference["cubes"][colour])
    assert shifted["instruction"] == reference["instruction"]


@pytest.mark.integration  # a real simulator (seconds)
@pytest.mark.parametrize("category", ["camera", "light", "texture", "noise"])
def test_visual_shifts_change_pixels_but_not_the_state(category, reference):
    shifted = observe({"category": category, "level": 2})
    assert_same_scene_and_state(shifted, reference)
    change = np.abs(shifted["image"] - reference["image"]).mean()
    assert change > 2.0, change
    if category == "camera":
        moved = np.linalg.norm(shifted["camera"] - reference["camera"])
        assert moved == pytest.approx(shifts.CAMERA_MOVE_M[1], abs=1e-6)
    else:
        np.testing.assert_array_equal(shifted["camera"], reference["camera"])
    if category == "noise":  # the noisy frame is the clean one, blurred and perturbed: close on average
        assert change < 3 * shifts.NOISE_STD[1]
    assert (category == "light") == (not np.array_equal(shifted["light"], reference["light"]))


@pytest.mark.integration  # a real simulator (seconds)
def test_the_language_shift_changes_only_the_prompt(reference):
    shifted = observe({"category": "language", "level": 3})
    np.testing.assert_array_equal(shifted["image"], reference["image"])
    np.testing.assert_array_equal(shifted["state"], reference["state"])
    assert shifted["instruction"] not in INSTRUCTIONS.values() and "green" in shifted["instruction"]
    assert shifted["instruction"] in [t.format(colour="green", other="red") for t in shifts.PARAPHRASES[2]]


@pytest.mark.integration  # a real simulator (seconds)
def test_the_robot_shift_changes_the_start_state_not_the_scene(reference):
    shifted = observe({"category": "robot_init", "level": 3})
    for colour in TARGETS:
        np.testing.assert_array_equal(shifted["cubes"][colour], reference["cubes"][colour])
    np.testing.assert_array_equal(shifted["camera"], reference["camera"])
    assert shifted["instruction"] == reference["instruction"]
    assert np.linalg.norm(shifted["state"][:3] - reference["state"][:3]) > 0.02  # the start point moved
    assert np.abs(shifted["state"][3:6] - reference["state"][3:6]).max() > 0.01  # the arm's posture turned the hand


@pytest.mark.integration  # a real simulator (seconds)
def test_the_layout_shift_moves_the_cubes_and_adds_distractors(reference):
    shifted = observe({"category": "layout", "level": 3})
    assert shifted["instruction"] == reference["instruction"]
    np.testing.assert_array_equal(shifted["camera"], reference["camera"])
    np.testing.assert_allclose(shifted["state"][:3], reference["state"][:3], atol=2e-3)  # same start
    moves = [np.linalg.norm(shifted["cubes"][c][:2] - reference["cubes"][c][:2]) for c in TARGETS]
    assert all(0.01 < m <= shifts.LAYOUT_MOVE_M[2] + 1e-3 for m in moves), moves
    boxes = np.stack(shifted["distractors"])
    assert len(boxes) == shifts.DISTRACTORS[2]
    cubes = np.stack([shifted["cubes"][c][:2] for c in TARGETS])
    gaps = np.linalg.norm(boxes[:, None, :2] - cubes[None], axis=-1)
    assert gaps.min() > DISTRACTOR_CLEARANCE_M - 0.01 and np.abs(boxes[:, 2] - shifted["cubes"]["red"][2]).max() < 0.01


@pytest.mark.integration
def test_seeded_levels_are_reproducible_and_another_seed_draws_anew():
    first = observe({"category": "texture", "level": 2, "seed": 0})
    again = observe({"category": "texture", "level": 2, "seed": 0})
    other = observe({"category": "texture", "level": 2, "seed": 1})
    np.testing.assert_array_equal(first["image"], again["image"])
    assert np.abs(first["image"] - other["image"]).mean() > 2.0


def test_draws_grow_with_the_level_and_depend_only_on_shift_and_episode_seed():
    image = np.full((32, 32, 3), 128, dtype=np.uint8)
    noise = [
        shifts.sensor_noise(image, shifts.Shift("noise", level), 7, 0, 0).astype(float).std() for level in (1, 2, 3)
    ]
    assert noise[0] < noise[1] < noise[2]
    cameras = [np.linalg.norm(shifts.camera_draw(shifts.Shift("camera", level), 7)[0]) for level in (1, 2, 3)]
    np.testing.assert_allclose(cameras, shifts.CAMERA_MOVE_M)
    gains = [
        abs(np.log(shifts.light_draw(shifts.Shift("light", level), 7, np.array([0, 0, -1.0]))[0]))
        for level in (1, 2, 3)
    ]
    assert gains[0] < gains[1] < gains[2]
    for category in shifts.CATEGORIES:
        a, b = shifts.Shift(category, 2).rng(7).normal(size=4), shifts.Shift(category, 2).rng(7).normal(size=4)
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, shifts.Shift(category, 2).rng(8).normal(size=4))
    frames = [shifts.sensor_noise(image, shifts.Shift("noise", 2), 7, t, 0) for t in (0, 1)]
    assert not np.array_equal(*frames)  # noise is drawn anew for every frame


def test_bad_shifts_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="shift category 'fog'"):
        shifts.Shift("fog", 1)
    with pytest.raises(ValueError, match="shift level 4"):
        shifts.Shift.from_dict({"category": "camera", "level": 4})
    with pytest.raises(ValueError, match="unknown keys"):
        shifts.Shift.from_dict({"category": "camera", "level": 1, "strength": 2})
    with pytest.raises(ValueError, match="shift categories"):
        list_episodes("demo_shift", categories=["fog"])


def test_the_shift_listing_pairs_every_shifted_episode_with_an_unshifted_scene():
    episodes = list_episodes("demo_shift")
    unshifted = [e for e in episodes if not e.category]
    assert len(unshifted) == 24 and len(episodes) == 24 * (1 + len(shifts.CATEGORIES))
    assert len({e.episode_id for e in episodes}) == len(episodes)
    seeds = {e.seed for e in unshifted}
    for category in shifts.CATEGORIES:
        group = [e for e in episodes if e.category == category]
        assert {e.seed for e in group} == seeds and all(e.task == TARGETS[e.seed % 2] for e in group)
        levels = [shifts.episode_level(e.episode_id) for e in group]
        assert sorted(levels) == sorted([1, 2, 3] * 8)
        assert all(
            e.env_kwargs["shift"] == {"category": category, "level": lv, "seed": 0} for e, lv in zip(group, levels)
        )
    assert [e.episode_id for e in unshifted] == [e.episode_id for e in list_episodes("demo", episodes_per_task=12)]
    small = list_episodes("demo_shift", episodes_per_task=1, categories=["camera"], levels=[2], shift_seed=5)
    camera = {"category": "camera", "level": 2, "seed": 5}
    assert [e.env_kwargs.get("shift") for e in small] == [None, None, camera, camera]


def test_shift_tables_report_each_category_and_level_next_to_the_unshifted_rate():
    records = [
        {"episode_id": f"demo/red/{i}", "suite": "demo", "task": "red", "category": "", "success": i < 3}
        for i in range(4)
    ]
    records += [
        {
            "episode_id": f"demo_shift/camera/{1 + i % 2}/red/{i}",
            "suite": "demo_shift",
            "task": "red",
            "category": "camera",
            "success": i == 0,
        }
        for i in range(4)
    ]
    records += [
        {
            "episode_id": f"demo_shift/noise/1/red/{i}",
            "suite": "demo_shift",
            "task": "red",
            "category": "noise",
            "success": True,
        }
        for i in range(2)
    ]
    tables = shifts.shift_tables(records)
    assert tables["in_distribution"]["success_rate"] == 0.75 and tables["shifted"]["episodes"] == 6
    assert tables["per_category"]["camera"]["success_rate"] == 0.25
    assert set(tables["per_level"]["camera"]) == {"1", "2"} and tables["per_level"]["camera"]["2"]["successes"] == 0
    assert tables["per_level"]["camera"]["1"]["success_rate"] == 0.5
    assert tables["drop"] == pytest.approx(0.75 - 3 / 6)
    scalars = shifts.shift_scalars(records)
    assert scalars["rollout/shift/noise/level_1/success"] == 1.0 and scalars["rollout/shift/pooled/success"] == 0.5
    assert shifts.shift_tables(records[:4]) == {} and shifts.shift_scalars(records[:4]) == {}
