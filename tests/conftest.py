"""Shared test settings: CPU only, offline, tiny sizes."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import importlib.util  # noqa: E402
import subprocess  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

# Mesa's llvmpipe (every MuJoCo GL context here) and triton's libtriton (imported by torch._dynamo, e.g. through
# torchvision.ops) each carry their own LLVM. Loading libtriton after Mesa's LLVM is in the process segfaults; the
# other order works (checked 2026-12-23). So a process that may create a GL context loads libtriton first (0.13 s),
# and any grouping of test files can share one process.
if importlib.util.find_spec("triton") is not None:
    import triton._C.libtriton  # noqa: E402, F401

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
