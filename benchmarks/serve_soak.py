"""Soak of ``vjepa-wam serve``: N well-behaved clients for a bounded time beside one hostile client.

One server process (``python -m vjepa_wam serve --model <export>``); this process runs ``--clients`` threads, each
one connection sending observations back to back for ``--seconds`` (every one must be answered: nothing lost),
and one hostile thread that cycles through what a broken or malicious client sends: a 0 x 0 image, NaN noise,
bytes that are not msgpack, a text frame, a message over ``--max-message-mb``, a fresh prompt every time (the
prompt cache's churn), reconnecting after each refusal.  Recorded: the good clients' round-trip P50 / P95 / P99,
answers and losses, the hostile refusals by kind, the server's resident memory (start, peak, end: /proc), and
whether ``/healthz`` and a fresh client are answered afterwards.  Written as the ``soak`` entry of
benchmarks/results/serve_<device>.json (the other entries, ``benchmarks/serve.py``'s, are kept).

    python benchmarks/serve_soak.py [--clients 4] [--seconds 60]     # make bench-serve-soak
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import RESULTS, machine, write_json  # noqa: E402
from benchmarks.serve import server_args, synthetic_export  # noqa: E402
from vjepa_wam.serve.process import serve_subprocess  # noqa: E402
from vjepa_wam.policy.request import PolicyRequest, WireKeys  # noqa: E402
from vjepa_wam.serve.protocol import packb, unpackb  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def observation(meta: dict, rng: np.random.Generator, size: int, prompt: str = "reach the red cube") -> dict:
    """An openpi client's observation: the current frame of every view (the server keeps the past ones)."""
    frames = {v: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for v in meta["views"]}
    request = PolicyRequest(frames, rng.normal(size=meta["state_dim"]).astype(np.float32), prompt)
    return request.to_dict(WireKeys.from_metadata(meta))


def connect(port: int):
    from websockets.sync.client import connect as ws_connect

    conn = ws_connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=60, legacy=True)
    return conn, unpackb(conn.recv(timeout=60))


def good_client(port: int, seconds: float, size: int, seed: int, out: dict) -> None:
    conn, meta = connect(port)
    rng, times, errors, sent = np.random.default_rng(seed), [], [], 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        message = packb(observation(meta, rng, size))
        t0 = time.perf_counter()
        conn.send(message)
        sent += 1
        reply = conn.recv(timeout=120)
        if isinstance(reply, str):
            errors.append(reply[:200])
            conn, meta = connect(port)
            continue
        actions = unpackb(reply)["actions"]
        times.append((time.perf_counter() - t0) * 1e3)
        if not np.isfinite(actions).all():
            errors.append("non-finite actions")
    conn.close()
    out.update(sent=sent, answered=len(times), errors=errors, times_ms=times)


def hostile_message(kind: str, meta: dict, good: dict, max_message_bytes: int) -> bytes | str:
    """What a broken or malicious client sends, by kind."""
    if kind == "empty_image":
        return packb({**good, meta["image_keys"][meta["views"][0]]: np.zeros((0, 0, 3), np.uint8)})
    if kind == "nan_noise":
        return packb({**good, "noise": np.full((meta["chunk"], meta["action_dim"]), np.nan, np.float32)})
    if kind == "oversized":
        return b"\x00" * (max_message_bytes + 1)
    return {"not_msgpack": b"\xc1\xc1\xc1 not msgpack", "text_frame": "hello"}.get(kind) or packb(good)


def hostile_client(port: int, seconds: float, size: int, max_message_bytes: int, out: dict) -> None:
    from websockets.exceptions import ConnectionClosed

    rng, refusals, served = np.random.default_rng(99), {}, 0
    deadline, i = time.monotonic() + seconds, 0
    while time.monotonic() < deadline:
        conn, meta = connect(port)
        kind = ("empty_image", "nan_noise", "not_msgpack", "text_frame", "oversized", "new_prompt")[i % 6]
        good = observation(meta, rng, size, prompt=f"hostile prompt {i}")
        message = hostile_message(kind, meta, good, max_message_bytes)
        try:
            conn.send(message)
            reply = conn.recv(timeout=120)
            if isinstance(reply, str):
                refusals[kind] = refusals.get(kind, 0) + 1
            else:
                served += 1
        except ConnectionClosed as err:  # the oversized message: closed by the server (1009)
            refusals[kind] = refusals.get(kind, 0) + 1
            out.setdefault("close_codes", {})[kind] = err.rcvd.code if err.rcvd else None
        conn.close()
        i += 1
    out.update(attempts=i, refusals=refusals, served_new_prompts=served)


def percentile(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values else float("nan")


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="an export to serve (default: a random-init export of the "
                                                  "CPU latency configuration, benchmarks/setup.py)")
    ap.add_argument("--clients", type=int, default=4, help="well-behaved clients")
    ap.add_argument("--seconds", type=float, default=60.0, help="how long every client runs")
    ap.add_argument("--image-size", type=int, default=128, help="side of the frames the clients send")
    ap.add_argument("--max-message-mb", type=float, default=8.0, help="the server's message cap")
    ap.add_argument("--threads", type=int, default=1, help="the server's torch threads")
    ap.add_argument("--out", default=None, help="results directory (default benchmarks/results)")
    args = ap.parse_args(argv)
    args.device, args.dtype = "cpu", "float32"
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model or str(synthetic_export(Path(tmp) / "export", "cpu"))
        served = ["--model", model, "--max-message-mb", str(args.max_message_mb)]
        with serve_subprocess(server_args(served, args), Path(tmp) / "server.log") as server:
            port, pid = server
            memory = {"start_mb": rss_mb(pid)}
            peak, stop = [memory["start_mb"]], threading.Event()

            def sample() -> None:
                while not stop.wait(0.5):
                    peak.append(rss_mb(pid))

            goods = [{} for _ in range(args.clients)]
            hostile: dict = {}
            threads = [threading.Thread(target=good_client, args=(port, args.seconds, args.image_size, i, goods[i]))
                       for i in range(args.clients)]
            threads.append(threading.Thread(target=hostile_client, args=(
                port, args.seconds, args.image_size, int(args.max_message_mb * 2**20), hostile)))
            threads.append(threading.Thread(target=sample))
            load = os.getloadavg()
            for t in threads:
                t.start()
            for t in threads[:-1]:
                t.join()
            stop.set()
            threads[-1].join()
            memory.update(peak_mb=round(max(peak), 1), end_mb=round(rss_mb(pid), 1))
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30) as reply:
                health = reply.read().decode().strip()
            after: dict = {}
            good_client(port, 1.0, args.image_size, 1234, after)
        server_log = (Path(tmp) / "server.log").read_text()
    times = [t for g in goods for t in g["times_ms"]]
    soak = {
        "command": "python benchmarks/serve_soak.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "policy": "random-init export of the CPU latency configuration" if args.model is None else args.model,
        "clients": args.clients, "seconds": args.seconds, "image_size": args.image_size, "threads": args.threads,
        "load_average_at_start": [round(x, 2) for x in load],
        "good": {"sent": sum(g["sent"] for g in goods), "answered": sum(g["answered"] for g in goods),
                 "lost": sum(g["sent"] - g["answered"] for g in goods),
                 "errors": [e for g in goods for e in g["errors"]],
                 "p50_ms": percentile(times, 50), "p95_ms": percentile(times, 95), "p99_ms": percentile(times, 99),
                 "max_ms": round(max(times), 3) if times else None},
        "hostile": hostile,
        "server_memory_mb": {k: round(v, 1) for k, v in memory.items()},
        "afterwards": {"healthz": health, "fresh_client_answered": after.get("answered", 0),
                       "fresh_client_errors": after.get("errors")},
        "server_log_warnings": server_log.count(" WARNING "),
        "machine": machine(),
    }  # fmt: skip
    name = "serve_cpu.json"
    existing = Path(args.out or RESULTS) / name
    payload = json.loads(existing.read_text()) if existing.is_file() else {}
    path = write_json(name, {**payload, "soak": soak}, args.out)
    print(json.dumps({k: soak[k] for k in ("good", "hostile", "server_memory_mb", "afterwards")}, indent=1))
    return path


if __name__ == "__main__":
    main()
