"""Cost of serving: round trips of ``vjepa-wam serve`` against the same policy in-process, and batched throughput.

One server process (``python -m vjepa_wam serve``), this process as its clients:

* round trip: the same observations answered alternately in-process (``WAMPolicy.act`` on one request:
  preprocessing + decision) and through the server (pack, send, the server's checks + the same decision, receive,
  unpack), interleaved call by call in one run; P50 / P95 of each, the overhead at the P50, and the transport (a
  round trip less the server's own decision time, ``server_timing.infer_ms``);
* throughput: 1, 2 and 4 clients (threads, one connection each) sending observations back to back for
  ``--seconds``, the levels interleaved over ``--rounds``; decisions per second and the server's mean batch.

    python benchmarks/serve.py --ckpt_path results/demo/runs/demo/version_0/checkpoints/last.ckpt   # make bench-serve
    python benchmarks/serve.py --policy reference --device cuda --dtype bfloat16    # benchmarks/gpu_check.sh

``--policy reference`` serves a random-init export of the three-view 256 px reference configuration of
``benchmarks/setup.py`` (V-JEPA 2.1 ViT-L, predictor 24 x 1024, expert 24 x 512, chunk 32 x 14; the tiny text
encoder: the prompt's embedding is cached, outside the per-decision cost).
Writes benchmarks/results/serve_<device>.json (``_reference`` / ``_cpu`` appended for those configurations).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json  # noqa: E402
from vjepa_wam.core.io import atomic_path, write_text_atomic  # noqa: E402
from vjepa_wam.policy import WAMPolicy  # noqa: E402
from vjepa_wam.serve.process import serve_subprocess  # noqa: E402
from vjepa_wam.serve.protocol import packb, unpackb  # noqa: E402
from vjepa_wam.policy.request import PolicyRequest, WireKeys  # noqa: E402

PROMPT = "reach the red cube"


def synthetic_export(out: Path, name: str) -> Path:
    """A random-init export of a latency configuration of ``benchmarks/setup.py`` (``reference`` or ``cpu``)."""
    from safetensors.torch import save_file

    from benchmarks.setup import CPU, REFERENCE
    from vjepa_wam.policy.export import CONFIG, WEIGHTS, write_manifest
    from vjepa_wam.policy.policy_config import PolicyConfig

    wam = {"reference": REFERENCE, "cpu": CPU}[name].wam
    unit = {"mode": "quantile", "actions_low": [-1.0] * wam.action_dim, "actions_high": [1.0] * wam.action_dim,
            "state_low": [-1.0] * wam.state_dim, "state_high": [1.0] * wam.state_dim}
    model = dataclasses.replace(wam, text_encoder="tiny_text")  # the served prompt is encoded on the fly
    config = PolicyConfig(model=model, encoder_contract_key=model.encoder_contract().key(), normalizer=unit,
                          training={"stage": "random init (latency only)"})
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / WEIGHTS) as tmp:
        save_file({k: v.contiguous() for k, v in config.build_model().state_dict().items()}, str(tmp))
    write_text_atomic(out / CONFIG, json.dumps(config.to_dict()))
    write_manifest(out)
    return out


def server_args(source: list[str], args: argparse.Namespace) -> list[str]:
    """``vjepa-wam serve`` arguments: the policy (``--model DIR`` or ``--ckpt_path X``) and the benchmark's settings."""
    return [*source, "--device", args.device, "--dtype", args.dtype, "--threads", str(args.threads)]


def observations(policy: WAMPolicy, count: int, size: int, seed: int = 0) -> list[PolicyRequest]:
    rng = np.random.default_rng(seed)
    return [PolicyRequest({v: rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8) for v in policy.views},
                          rng.normal(size=policy.state_dim).astype(np.float32), PROMPT, f"bench/{i}")
            for i in range(count)]  # fmt: skip


class Client:
    """One connection speaking the protocol (the wire format of openpi-client's ``WebsocketClientPolicy``)."""

    def __init__(self, port: int) -> None:
        from websockets.sync.client import connect

        self.conn = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, legacy=True)
        self.meta = unpackb(self.conn.recv())

    def message(self, request: PolicyRequest) -> dict:
        return request.to_dict(WireKeys.from_metadata(self.meta))

    def infer(self, obs: dict) -> dict:
        self.conn.send(packb(obs))
        reply = self.conn.recv()
        if isinstance(reply, str):
            raise RuntimeError(reply)
        return unpackb(reply)


def _stats(times_ms: list[float]) -> dict:
    ordered = sorted(times_ms)
    return {"p50_ms": round(statistics.median(ordered), 3),
            "p95_ms": round(ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))], 3),
            "mean_ms": round(statistics.fmean(ordered), 3), "calls": len(ordered)}  # fmt: skip


def round_trips(policy: WAMPolicy, client: Client, requests: list[PolicyRequest], sync) -> dict:
    """In-process and served calls on the same observations, alternating."""
    local, served, server_infer = [], [], []
    messages = [client.message(r) for r in requests]
    for request, message in zip(requests, messages):
        t0 = time.perf_counter()
        policy.act([request])
        sync()
        local.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        out = client.infer(message)
        served.append((time.perf_counter() - t0) * 1e3)
        server_infer.append(out["server_timing"]["infer_ms"])
        assert out["actions"].shape == (policy.chunk, policy.action_dim)
    a, b = _stats(local), _stats(served)
    overhead = b["p50_ms"] - a["p50_ms"]
    transport = [s - i for s, i in zip(served, server_infer)]  # the round trip less the server's decision
    return {"in_process": a, "served": b, "server_decision": _stats(server_infer), "transport": _stats(transport),
            "overhead_p50_ms": round(overhead, 3),
            "overhead_fraction_of_in_process_p50": round(overhead / a["p50_ms"], 4)}  # fmt: skip


def throughput(port: int, clients: int, message: dict, seconds: float) -> dict:
    """Decisions per second with ``clients`` connections sending back to back."""
    conns = [Client(port) for _ in range(clients)]
    for c in conns:
        c.infer(message)  # connected and counted by the server
    done, batches, stop = [0] * clients, [], time.perf_counter() + seconds

    def run(i: int) -> None:
        while time.perf_counter() < stop:
            batches.append(conns[i].infer(message)["server_timing"]["batch"])
            done[i] += 1

    start = time.perf_counter()
    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    for c in conns:
        c.conn.close()
    return {"decisions": sum(done), "seconds": round(wall, 3), "decisions_per_s": sum(done) / wall,
            "mean_batch": statistics.fmean(batches) if batches else 0.0}


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", choices=["checkpoint", "reference", "cpu"], default="checkpoint",
                    help="the --ckpt_path checkpoint, or a random-init export of a benchmarks/setup.py configuration")
    ap.add_argument("--ckpt_path", default="results/demo/runs/demo/version_0/checkpoints/last.ckpt",
                    help="the served checkpoint (default: the make demo one)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the server and of this process")
    ap.add_argument("--calls", type=int, default=100, help="round trips of each kind")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=10.0, help="per throughput measurement")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the 1 / 2 / 4 client levels")
    ap.add_argument("--out", default=None, help="results directory (default benchmarks/results)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    started, load = time.perf_counter(), [round(x, 2) for x in os.getloadavg()]
    from vjepa_wam.models.inference import InferenceOptions

    options = InferenceOptions(dtype=args.dtype)
    with tempfile.TemporaryDirectory() as tmp:
        if args.policy != "checkpoint":
            folder = synthetic_export(Path(tmp) / args.policy, args.policy)
            source, policy = ["--model", str(folder)], WAMPolicy.from_pretrained(folder, args.device, None, options)
        else:
            if not Path(args.ckpt_path).is_file():
                raise FileNotFoundError(f"--ckpt_path {args.ckpt_path} not found (run `make demo` first)")
            source = ["--ckpt_path", args.ckpt_path]
            policy = WAMPolicy.from_checkpoint(args.ckpt_path, args.device, None, options)
        sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
        with serve_subprocess(server_args(source, args), Path(tmp) / "server.log") as server:
            port = server.port
            client = Client(port)
            size = policy.image_size
            warm = observations(policy, args.warmup, size, seed=1)
            round_trips(policy, client, warm, sync)
            rt = round_trips(policy, client, observations(policy, args.calls, size), sync)
            message = client.message(observations(policy, 1, size, seed=2)[0])
            client.conn.close()  # an open, idle connection would make every batch wait for it
            levels: dict[int, list[dict]] = {1: [], 2: [], 4: []}
            for _ in range(args.rounds):
                for n in levels:
                    levels[n].append(throughput(port, n, message, args.seconds))
    rate = {n: statistics.median(r["decisions_per_s"] for r in runs) for n, runs in levels.items()}
    payload = {
        "command": "python benchmarks/serve.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "policy": args.policy if args.policy != "checkpoint" else args.ckpt_path, "device": args.device,
        "dtype": args.dtype, "threads": args.threads, "views": policy.views, "image_size": policy.image_size,
        "euler_steps": policy.core.euler_steps, "machine": machine(), "load_average_at_start": load,
        "round_trip": {**rt, "target_overhead_fraction": 0.10,
                       "target_met": rt["overhead_fraction_of_in_process_p50"] <= 0.10},
        "throughput": {
            "clients": {str(n): {"decisions_per_s_median": round(rate[n], 3),
                                 "rounds": [{k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}
                                            for r in runs]} for n, runs in levels.items()},
            "speedup_4_clients_vs_1": round(rate[4] / rate[1], 3),
            "speedup_2_clients_vs_1": round(rate[2] / rate[1], 3),
            "target_speedup_4_vs_1": 1.5, "target_met": rate[4] / rate[1] >= 1.5,
        },
        "wall_s": round(time.perf_counter() - started, 1),
    }  # fmt: skip
    slug = "cpu" if args.device == "cpu" else re.sub(r"[^a-z0-9]+", "_", torch.cuda.get_device_name(0).lower())
    path = write_json(f"serve_{slug}{'' if args.policy == 'checkpoint' else '_' + args.policy}.json", payload, args.out)
    print(json.dumps({"round_trip": payload["round_trip"], "throughput_speedup_4_vs_1":
                      payload["throughput"]["speedup_4_clients_vs_1"]}, indent=1))
    print(f"-> {path}")
    return path


if __name__ == "__main__":
    main()
