"""``vjepa-wam-prep latents`` under ``torchrun``: two gloo ranks write the one-process cache byte for byte, and a
rank killed with SIGKILL mid-run leaves a cache that a rerun completes to the same bytes."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from data_prep.latents import Ranks, write_latents
from data_prep.libero_hdf5 import LiberoHDF5Source
from data_prep.shards import write_dataset
from data_prep.testing import write_libero_hdf5, write_model_config
from vjepa_wam.data.samples import SampleSpec

REPO = Path(__file__).resolve().parents[2]
SPEC = dict(chunk=4, decision_stride=1)
CLI = ["latents", "--device", "cpu", "--stride", "1", "--batch-size", "3"]


def test_ranks_share_the_shards_disjointly_and_completely():
    shares = [Ranks(r, 3).share(8) for r in range(3)]
    assert shares == [[0, 3, 6], [1, 4, 7], [2, 5]]
    assert Ranks().share(4) == [0, 1, 2, 3]


def _files(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _torchrun(root: Path) -> subprocess.Popen:
    config = write_model_config(root.parent / "model.yaml", encoder="vjepa2_1_tiny", chunk=SPEC["chunk"])
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "data_prep.cli", *CLI, "--root", str(root), "--config", str(config)]
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1"}
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _rank_process(launcher: subprocess.Popen, rank: int, timeout_s: float = 120) -> psutil.Process:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for child in psutil.Process(launcher.pid).children():
            try:
                if child.environ().get("RANK") == str(rank):
                    return child
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.05)
    raise AssertionError(f"torchrun started no rank {rank} within {timeout_s} s")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Eight one-episode shards (so each rank has four) and their one-process latent cache, moved aside."""
    base = tmp_path_factory.mktemp("dist")
    for k in range(4):
        write_libero_hdf5(base / "src" / "libero_goal" / f"task{k}_demo.hdf5", n_demos=2, T=14, image_size=16,
                          instruction=f"task {k}", seed=k)
    root = base / "root"
    write_dataset(LiberoHDF5Source(base / "src"), root, shard_size=1)
    single = write_latents(root, "vjepa2_1_tiny", device="cpu", spec=SampleSpec(**SPEC), batch_size=3)
    reference = _files(single)
    (root / "latents").rename(base / "single")
    return root, single, reference


@pytest.mark.integration
def test_two_gloo_ranks_write_the_one_process_cache_byte_for_byte(dataset):
    root, single, reference = dataset
    proc = _torchrun(root)
    output = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, output[-3000:]
    assert output.count(" MB per sample -> ") == 1  # rank 0 alone reports
    assert _files(single) == reference  # same names, same bytes (manifest, geometry, every shard and summary)
    shutil.rmtree(root / "latents")


@pytest.mark.integration
def test_a_rank_killed_mid_run_then_a_rerun_completes_the_same_cache(dataset):
    root, single, reference = dataset
    proc = _torchrun(root)
    victim = _rank_process(proc, 1)
    first = single / "shards" / "latents-000001.json"  # rank 1's first shard
    deadline = time.monotonic() + 240
    while not first.is_file() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.kill(victim.pid, signal.SIGKILL)
    output = proc.communicate(timeout=120)[0]
    assert proc.returncode != 0, output[-3000:]
    assert not (single / "manifest.json").exists()  # no manifest merged from a partial cache
    kept = {p.name: p.stat().st_mtime_ns for p in (single / "shards").glob("*.tar")}
    assert 0 < len(kept) < 8, sorted(kept)  # killed mid-run: some shards written, some not

    proc = _torchrun(root)
    output = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, output[-3000:]
    assert _files(single) == reference  # no leftover temporary file, every byte as in one process
    assert {p: (single / "shards" / p).stat().st_mtime_ns for p in kept} == kept  # only the missing were redone
    shutil.rmtree(root / "latents")
