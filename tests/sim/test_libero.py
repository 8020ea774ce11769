"""The real LIBERO simulator (libero_spatial task 0, init state 0) under the protocol, in-process and in a worker."""

from __future__ import annotations

import numpy as np
import pytest

from vjepa_wam.sim import EpisodeSpec, list_episodes, run_episode, run_evaluation
from vjepa_wam.sim.libero import LIBERO_CAMERAS, LIBERO_PROTOCOL, LiberoEnv

from .fake_envs import ConstantPolicy

SETTLE = np.array([0, 0, 0, 0, 0, 0, -1.0])


def test_protocol_constants_equal_the_published_ones():
    p = LIBERO_PROTOCOL
    assert p.seed == 7 and p.settle_steps == 10 and p.settle_action == (0, 0, 0, 0, 0, 0, -1)
    assert dict(p.max_steps) == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
    assert (p.render_size, p.model_size, p.rotate_180) == (256, 224, True)
    assert (p.chunk, p.exec_steps, p.past_offset, p.binarize_gripper) == (32, 16, 4, True)
    assert (p.state_dim, p.action_dim, p.episodes_per_task, p.tasks_per_suite) == (8, 7, 50, 10)
    assert p.cameras == ("agentview", "wrist") and LIBERO_CAMERAS["wrist"] == "robot0_eye_in_hand"
    episodes = list_episodes("libero")
    assert len(episodes) == 2000 and {e.seed for e in episodes} == {7}
    assert [e.init_state for e in episodes[:50]] == list(range(50))


@pytest.fixture(scope="module")
def libero_env():
    env = LiberoEnv("libero_spatial", 0, max_steps=20)
    yield env
    env.close()


class RecordingEnv:
    """Wraps an env: records (action, render) of every step; passes the spec through."""

    def __init__(self, env):
        self.env, self.spec, self.calls = env, env.spec, []

    def reset(self, **kwargs):
        return self.env.reset(**kwargs)

    def step(self, action, render=True):
        self.calls.append((np.array(action), render))
        return self.env.step(action, render)


@pytest.mark.integration
def test_protocol_loop_on_the_real_simulator(libero_env):
    env = RecordingEnv(libero_env)
    seen = []

    def act(request):
        sim = libero_env.sim
        raw = {v: sim.render(camera_name=LIBERO_CAMERAS[v], width=256, height=256) for v in libero_env.spec.cameras}
        raw["eef"] = sim.data.site_xpos[sim.model.site_name2id("gripper0_grip_site")].copy()
        seen.append((request, raw))
        chunk = np.zeros((32, 7))
        chunk[:, 2], chunk[:, 6] = 0.4, -0.2  # up, gripper "open" but not yet binarized
        return chunk

    outcome = run_episode(env, EpisodeSpec("t", "libero_spatial", "task00", seed=7, init_state=0), act)
    assert (outcome.success, outcome.steps, outcome.reason) == (False, 20, "max_steps")
    assert "black bowl" in outcome.instruction
    # 10 settling steps with the neutral action, rendering only the last; then 20 policy steps
    assert len(env.calls) == 30 and all((a == SETTLE).all() for a, _ in env.calls[:10])
    assert [k for k, (_, render) in enumerate(env.calls) if render] == [9, 10 + 12 - 1, 10 + 16 - 1]
    assert all(a[6] == -1.0 for a, _ in env.calls[10:])  # binarized gripper
    request, raw = seen[0]
    for camera in libero_env.spec.cameras:
        frames = request.frames[camera]
        assert frames.shape == (2, 256, 256, 3) and frames.dtype == np.uint8
        assert (frames[0] == frames[1]).all()  # no frame 4 steps before the first
        # The robot is at rest after settling: the observation is the render rotated by 180 degrees.
        assert np.abs(frames[1].astype(int) - raw[camera][::-1, ::-1]).mean() < 1.0
        assert np.abs(frames[1].astype(int) - raw[camera]).mean() > 10.0
    assert request.state.shape == (8,) and request.state.dtype == np.float32
    np.testing.assert_allclose(request.state[:3], raw["eef"], atol=2e-3)
    np.testing.assert_allclose(request.state[6:], [0.04, -0.04], atol=5e-3)  # gripper qpos: open
    second = seen[1][0]
    assert not (second.frames["agentview"][0] == second.frames["agentview"][1]).all()  # moved between t=12 and 16


@pytest.mark.integration
def test_gated_rendering_gives_the_same_frames_as_rendering_every_step(libero_env):
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, size=(8, 7))
    runs = []
    for render_all in (True, False):
        libero_env.reset(seed=7, init_state=0, render=render_all)
        frames = {}
        for t, action in enumerate(actions, start=1):
            obs, _ = libero_env.step(action, render=render_all or t in (4, 8))
            if t in (4, 8):
                frames[t] = obs.images
        runs.append(frames)
    for t in (4, 8):
        for camera in libero_env.spec.cameras:
            assert (runs[0][t][camera] == runs[1][t][camera]).all()


@pytest.mark.integration
def test_success_flag_is_raised_when_the_goal_holds(libero_env):
    libero_env.reset(seed=7, init_state=0, render=False)
    _, success = libero_env.step(SETTLE, render=False)
    assert not success
    sim = libero_env.sim
    joint = sim.model.joint_name2id("akita_black_bowl_1_joint0")
    qpos, qvel = sim.model.jnt_qposadr[joint], sim.model.jnt_dofadr[joint]
    sim.data.qpos[qpos:qpos + 3] = sim.data.body_xpos[sim.model.body_name2id("plate_1_main")] + [0, 0, 0.05]
    sim.data.qvel[qvel:qvel + 6] = 0.0
    sim.forward()  # the bowl now rests above the plate: "(On akita_black_bowl_1 plate_1)"
    flags = [libero_env.step(SETTLE, render=False)[1] for _ in range(10)]
    assert any(flags)


@pytest.mark.integration
def test_a_segment_through_a_worker(tmp_path):
    policy = ConstantPolicy(steps=32, action_dim=7, value=0.0)
    episodes = list_episodes("libero_spatial", tasks=["0"], episodes_per_task=1)
    summary = run_evaluation("libero_spatial", {"max_steps": 24}, episodes, policy, num_workers=1,
                             out_jsonl=tmp_path / "libero.jsonl", timeout_s=300)
    (record,) = summary.records
    assert (record["success"], record["steps"], record["failure_reason"]) == (False, 24, "max_steps")
    assert record["init_state"] == 0 and record["seed"] == 7 and "black bowl" in record["instruction"]
    assert policy.batches == [["libero_spatial/00/000"]] * 2  # decisions at t=0 and t=16


@pytest.mark.integration
def test_a_script_may_load_torchs_triton_after_it_built_an_env(tmp_path):
    """A user script that builds a LIBERO env and then loads a policy (torch._dynamo imports libtriton) used to die:
    libtriton loaded after Mesa's LLVM segfaults. The adapter loads it first (a fresh process: the test process
    has it loaded already)."""
    import os
    import subprocess
    import sys

    pytest.importorskip("triton")
    script = ("from vjepa_wam.sim.libero import LiberoEnv\n"
              "env = LiberoEnv('libero_spatial', 0, image_size=32, max_steps=2)\n"
              "obs = env.reset(init_state=0)\n"
              "import triton._C.libtriton\n"
              "print('rendered', obs.images['agentview'].shape)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                          env={**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "rendered (32, 32, 3)" in done.stdout
