"""Shared test settings: CPU only, offline, tiny sizes."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import subprocess  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from vjepa_wam.sim.base import load_llvm_users_in_order  # noqa: E402

# Mesa's llvmpipe (every MuJoCo GL context here) and triton's libtriton each carry their own LLVM, and libtriton
# loaded after Mesa's segfaults (checked 2026-12-23). The simulator adapters load it first; some tests open GL
# contexts through robosuite directly, so the test process loads it at the start (0.13 s), and any grouping of
# test files can share one process.
load_llvm_users_in_order()

# One intra-op thread: tiny models gain nothing from two, and simulator workers / DDP ranks run beside the tests
# (two OpenMP threads on a busy 2-core machine make a tiny step ~20-70x slower).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def client_python(request) -> Path:
    """openpi-client 0.1.2's numpy < 2 environment, built by ``make client-venv`` (kept in pytest's cache)."""
    import fcntl

    venv = request.config.cache.mkdir("client_venv_openpi_0_1_2")
    python = venv / "bin" / "python"
    # one build for all test processes: a second one waits on the lock, then finds the venv ready
    with open(venv.parent / "client_venv_openpi_0_1_2.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        probe = [python, "-c", "import openpi_client.websocket_client_policy, msgpack, websockets"]
        if python.exists() and subprocess.run(probe).returncode == 0:
            return python
        repo = Path(__file__).resolve().parents[1]
        build = subprocess.run(["make", "-C", str(repo), "client-venv", f"CLIENT_VENV={venv}"], capture_output=True,
                               text=True)
        if build.returncode != 0:
            pytest.fail(f"`make client-venv` failed (it needs `python3 -m venv` and PyPI): {build.stderr[-2000:]}")
    return python


# The longest files (their summed test time, `make test` with --durations on 2026-12-24), run first: pytest-xdist
# hands files to its workers in collection order (`make test` turns off its own order, most tests first), so none of
# them starts last and leaves one worker running alone at the end. Every other file keeps its place.
LONGEST_FILES = (
    "tests/experiments/test_libero_cpu.py",  # the whole LIBERO pipeline in miniature, in and out of process
    "tests/callbacks/test_rollout_eval.py",
    "tests/experiments/test_demo.py",
    "tests/benchmarks/test_latency_protocol.py",
    "tests/modules/test_libero_plus_rollout.py",
    "tests/models/test_wam.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))
