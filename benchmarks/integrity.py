"""Cost of checking shard checksums while reading -> benchmarks/results/integrity_cpu.json.

Reads one episode shard (LIBERO-like: 128 px, two views) record by record, interleaved over several rounds:

* ``random_access``: tar in random-access mode, no checksum (how shards were read before they were checked);
* ``stream``: the streaming reader (``iter_records``) without a checksum;
* ``stream_sha256``: the same, hashing every byte as it streams (training, ``stats``, ``latents``);
* ``verify_then_stream``: the whole file hashed first, then read (``skip_corrupt_shards``).

Reports MB/s of each (median over rounds) and their ratio to ``random_access`` within each round: on its own, the
reader is bound by sha256 (hashlib's throughput on the machine is reported beside it).  What that costs a training
run is the second measurement: one epoch of the online-mode training stream over LIBERO-like 128 px episodes
(clips cut, batches collated) against the time to hash the same shards, interleaved; their ratio is the share of
the stream's time spent on checksums.

    python -m benchmarks.integrity [--episodes 8 --frames 80 --image-size 128 --rounds 7]
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import machine, write_json
from vjepa_wam.data.shards import EPISODE_MEMBERS, Episode, encode_episode, iter_records, verify_shard, write_tar_atomic


def write_shard(path: Path, episodes: int, frames: int, size: int) -> str:
    rng = np.random.default_rng(0)
    members = []
    for i in range(episodes):
        views = {v: rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8) for v in ("agentview", "wrist")}
        ep = Episode(f"episode_{i:03d}", views, rng.normal(size=(frames, 7)).astype(np.float32),
                     rng.normal(size=(frames, 8)).astype(np.float32), ["pick up the bowl"], 20.0)
        members += encode_episode(ep)
    return write_tar_atomic(path, members)


def random_access(path: Path, sha256: str) -> int:
    records = 0
    with tarfile.open(path, "r:") as tar:
        for info in tar:
            tar.extractfile(info).read()
            records += info.name.endswith(".meta.json")
    return records


def stream(path: Path, sha256: str) -> int:
    return sum(1 for _ in iter_records(path, require=EPISODE_MEMBERS))


def stream_sha256(path: Path, sha256: str) -> int:
    return sum(1 for _ in iter_records(path, sha256=sha256, require=EPISODE_MEMBERS))


def verify_then_stream(path: Path, sha256: str) -> int:
    assert verify_shard(path, sha256) is None
    return stream(path, sha256)


READERS = {f.__name__: f for f in (random_access, stream, stream_sha256, verify_then_stream)}


def hashlib_mb_per_s() -> float:
    block = np.random.default_rng(0).bytes(64 << 20)
    start = time.perf_counter()
    hashlib.sha256(block).hexdigest()
    return round(len(block) / 1e6 / (time.perf_counter() - start), 1)


def stream_share(tmp: Path, rounds: int, frames: int, size: int) -> dict:
    """Seconds of one online-mode training epoch vs seconds to hash its shards (median over rounds)."""
    from data_prep.libero_hdf5 import LiberoHDF5Source
    from data_prep.shards import write_dataset
    from data_prep.stats import compute_stats
    from data_prep.testing import write_libero_hdf5
    from data_prep.text import write_text_cache
    from vjepa_wam.data.datamodules import JointDataModule
    from vjepa_wam.data.shards import sha256_file

    for i in range(2):
        write_libero_hdf5(tmp / "src" / f"task_{i}_demo.hdf5", 2, frames, size, f"task {i}", seed=i)
    root = tmp / "root"
    manifest = write_dataset(LiberoHDF5Source(tmp / "src"), root, shard_size=1)
    compute_stats(root)
    write_text_cache(root, "tiny_text", device="cpu")
    dm = JointDataModule(root=str(root), latents="online", encoder="vjepa2_1_tiny", text_encoder="tiny_text",
                         chunk=32, batch_size=8, num_workers=0, shuffle_buffer=64)
    loader = dm.dataloader("train")
    epoch, hashing, samples = [], [], 0
    for _ in range(rounds):
        start = time.perf_counter()
        samples = sum(len(b["sample_id"]) for b in loader)
        epoch.append(time.perf_counter() - start)
        start = time.perf_counter()
        for shard in manifest["shards"]:
            sha256_file(root / shard["path"])
        hashing.append(time.perf_counter() - start)
    return {"episodes": manifest["episodes"], "samples_per_epoch": samples,
            "epoch_s": round(statistics.median(epoch), 3), "hash_s": round(statistics.median(hashing), 3),
            "checksum_share": round(statistics.median(h / e for h, e in zip(hashing, epoch)), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "episodes-000000.tar"
        sha256 = write_shard(path, args.episodes, args.frames, args.image_size)
        megabytes = path.stat().st_size / 1e6
        seconds: dict[str, list[float]] = {name: [] for name in READERS}
        for name, reader in READERS.items():  # warm the page cache and check every reader reads every record
            assert reader(path, sha256) == args.episodes, name
        for _ in range(args.rounds):
            for name, reader in READERS.items():
                start = time.perf_counter()
                reader(path, sha256)
                seconds[name].append(time.perf_counter() - start)
        share = stream_share(Path(tmp), args.rounds, args.frames, args.image_size)
    rows = {
        name: {
            "MB_per_s": round(megabytes / statistics.median(s), 1),
            "ratio_to_random_access": round(
                statistics.median(t / r for t, r in zip(s, seconds["random_access"])), 3
            ),
        }
        for name, s in seconds.items()
    }
    payload = {"machine": machine(), "command": "python -m benchmarks.integrity", "shard_MB": round(megabytes, 1),
               "episodes": args.episodes, "frames": args.frames, "image_size": args.image_size,
               "rounds": args.rounds, "hashlib_sha256_MB_per_s": hashlib_mb_per_s(), "readers": rows,
               "online_stream": share}
    print(write_json("integrity_cpu.json", payload))
    for name, row in rows.items():
        print(f"{name:20s} {row['MB_per_s']:8.1f} MB/s  x{row['ratio_to_random_access']:.2f} of random_access time")
    print(f"sha256 alone {payload['hashlib_sha256_MB_per_s']} MB/s; online stream: {share}")


if __name__ == "__main__":
    main()
