"""``vjepa-wam serve``: a trained policy behind openpi's websocket protocol (``vjepa_wam.serve.protocol``).

On connect the server sends its metadata; then each observation is answered with ``{"actions": (K, A) float32
(denormalized), "server_timing": {...}}``.  Observations of all connected clients that arrive while the model is
busy, or within ``batch_window_ms`` of each other, share one batched forward pass (the rollout evaluator's
batching); one client alone never waits.  A bad observation is answered with the protocol's error text and
logged, its connection closed (code 1011, as openpi's server does); other and new connections are served on.
``GET /healthz`` answers ``OK``; with an API key, websocket clients must send ``Authorization: Api-Key <key>``.

    vjepa-wam serve --ckpt_path last.ckpt [--config C ...] [--host 127.0.0.1] [--port 8000] [--api-key K]
    vjepa-wam serve --model exported_dir
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import http
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vjepa_wam.policy import WAMPolicy
from vjepa_wam.serve.protocol import STEP_KEY, FrameHistory, Observation, ObservationSpec, packb, unpackb

log = logging.getLogger("vjepa_wam.serve")


def metadata(policy: WAMPolicy, spec: ObservationSpec, call_stride: int) -> dict[str, Any]:
    """What a client learns on connect."""
    return {
        "server": "vjepa_wam", "protocol": "openpi websocket, msgpack-numpy",
        "views": policy.views, "image_keys": spec.image_keys, "past_image_keys": spec.past_keys,
        "state_key": spec.state_key, "prompt_key": spec.prompt_key, "expected_keys": spec.required_keys,
        "image_size": policy.image_size, "image_format": "(H, W, 3) uint8, any size (resized on the server)",
        "state_dim": policy.state_dim, "action_dim": policy.action_dim, "chunk": policy.chunk,
        "action_horizon": policy.chunk, "euler_steps": policy.core.options.steps,
        "past_frame": {
            "offset_steps": policy.past_offset,
            "explicit": "send <image key>_past: the frame offset_steps control steps before the current one",
            "history": f"else the server keeps each connection's frames by '{STEP_KEY}' (the client's control-step "
                       f"counter, 0 at an episode's start) or, without it, {call_stride} steps per observation",
        },
        "optional_keys": {STEP_KEY: "int control step", "noise": f"({policy.chunk}, {policy.action_dim}) float32"},
    }  # fmt: skip


@dataclass
class _Pending:
    obs: Observation
    future: asyncio.Future


class Batcher:
    """Collects observations from every connection into batched decisions.

    A decision runs in the event loop's own thread, as openpi's server runs its policy: the observations that
    arrive meanwhile wait in their sockets and form the next batch, and no thread hand-off (an OS wake-up on each
    side) is added to a round trip.

    Args:
        policy: the served policy.
        max_batch: most observations per forward pass.
        window_s: how long the first observation of a batch waits for those of the other connected clients (a row's
            actions agree with the row alone to rounding, ~1e-7: batching changes the summation order).
    """

    def __init__(self, policy: WAMPolicy, max_batch: int = 32, window_s: float = 0.01) -> None:
        self.policy, self.max_batch, self.window_s = policy, max_batch, window_s
        self.queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self.clients = 0  # open connections
        self.batches: list[int] = []  # sizes, for the benchmarks and tests

    async def submit(self, obs: Observation) -> dict[str, Any]:
        future = asyncio.get_running_loop().create_future()
        self.queue.put_nowait(_Pending(obs, future))
        return await future

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            deadline = loop.time() + self.window_s
            while len(batch) < self.max_batch:
                if not self.queue.empty():
                    batch.append(self.queue.get_nowait())
                    continue
                left = deadline - loop.time()
                if len(batch) >= self.clients or left <= 0:  # nobody else to wait for
                    break
                try:
                    batch.append(await asyncio.wait_for(self.queue.get(), left))
                except TimeoutError:
                    break
            self.batches.append(len(batch))
            started = time.monotonic()
            try:
                chunks = self.infer([p.obs for p in batch])
            except Exception as err:  # noqa: BLE001 -- every waiting connection gets the error, the server lives on
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(err)
                continue
            infer_ms = (time.monotonic() - started) * 1e3
            for p, chunk in zip(batch, chunks):
                if not p.future.done():
                    p.future.set_result({"actions": chunk, "server_timing": {"infer_ms": infer_ms,
                                                                             "batch": len(batch)}})

    def infer(self, observations: list[Observation]) -> list[np.ndarray]:
        """One forward pass: (K, A) float32 raw action chunks, one per observation."""
        policy = self.policy
        pixels = torch.cat([policy.pixels(_video(o, policy.views)) for o in observations])
        states = np.stack([o.state for o in observations])
        noise = None
        if any(o.noise_KA is not None for o in observations):
            noise = torch.stack([torch.randn(policy.chunk, policy.action_dim) if o.noise_KA is None
                                 else torch.from_numpy(o.noise_KA) for o in observations])
        actions = policy.decide(pixels, states, [o.prompt for o in observations], noise,
                                [o.prefix for o in observations])
        return [a.astype(np.float32) for a in actions]


def _resized(frame_HWC: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A uint8 frame stretch-resized to ``size`` (bilinear, antialiased); itself when already that size."""
    if frame_HWC.shape[:2] == size:
        return frame_HWC
    x = torch.from_numpy(np.ascontiguousarray(frame_HWC)).permute(2, 0, 1)[None].float()
    x = torch.nn.functional.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return x[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def _video(obs: Observation, views: list[str]) -> torch.Tensor:
    """(1, V, 2, C, H, W) uint8 of one observation (every frame at the first view's current size)."""
    size = obs.frames[views[0]].shape[1:3]
    clips = [np.stack([_resized(f, size) for f in obs.frames[v]]) for v in views]
    return torch.from_numpy(np.stack(clips)).permute(0, 1, 4, 2, 3)[None].contiguous()


class PolicyServer:
    """The websocket server of one policy.

    Args:
        policy: the policy to serve.
        spec: the observation keys and checks.
        host: interface to bind (127.0.0.1: this machine only).
        port: TCP port (0: any free port, printed when listening).
        api_key: when set, clients must send ``Authorization: Api-Key <key>``.
        call_stride: control steps between observations of a client that sends neither past frames nor ``step``.
        batch_window_ms: how long an observation waits for other clients' to share its forward pass.
        max_batch: most observations per forward pass.
    """

    def __init__(self, policy: WAMPolicy, spec: ObservationSpec, host: str = "127.0.0.1", port: int = 8000,
                 api_key: str | None = None, call_stride: int | None = None, batch_window_ms: float = 10.0,
                 max_batch: int = 32) -> None:
        self.policy, self.spec, self.host, self.port, self.api_key = policy, spec, host, port, api_key
        self.call_stride = call_stride or policy.past_offset
        self.metadata = metadata(policy, spec, self.call_stride)
        self.batcher = Batcher(policy, max_batch, batch_window_ms / 1e3)

    def _process_request(self, connection, request):
        """``/healthz`` and the API key, before the websocket handshake."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        sent = request.headers.get("Authorization") or ""
        if self.api_key is not None and not hmac.compare_digest(sent.encode(), f"Api-Key {self.api_key}".encode()):
            log.warning("refused a connection from %s: missing or wrong API key", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong 'Authorization: Api-Key'\n")
        return None

    async def _handle(self, ws) -> None:
        import websockets

        peer = ws.remote_address
        log.info("connection from %s", peer)
        history = FrameHistory(self.policy.past_offset, self.call_stride)
        await ws.send(packb(self.metadata))
        self.batcher.clients += 1
        try:
            while True:
                raw = await ws.recv()
                try:
                    obs = self._observation(raw, history)
                except ValueError as err:
                    log.warning("bad observation from %s: %s", peer, err)
                    await ws.send(f"ValueError: {err}")
                    await ws.close(websockets.frames.CloseCode.INTERNAL_ERROR, "bad observation (see previous frame)")
                    return
                try:
                    result = await self.batcher.submit(obs)
                except Exception as err:  # noqa: BLE001 -- reported to this client, logged, the server lives on
                    log.exception("inference failed for %s", peer)
                    await ws.send(f"{type(err).__name__}: {err}")
                    await ws.close(websockets.frames.CloseCode.INTERNAL_ERROR, "inference failed (see previous frame)")
                    return
                await ws.send(packb(result))
        except websockets.ConnectionClosed:
            pass
        finally:
            self.batcher.clients -= 1
            log.info("connection from %s closed", peer)

    def _observation(self, raw: bytes | str, history: FrameHistory) -> Observation:
        if isinstance(raw, str):
            raise ValueError("expected a binary msgpack-numpy frame, got text")
        try:
            message = unpackb(raw)
        except Exception as err:  # noqa: BLE001 -- any undecodable frame is the client's error
            raise ValueError(f"not a msgpack-numpy message ({err})") from err
        current, past, obs = self.spec.parse(message)
        kept = history.past(current, obs.step, obs.prompt)
        obs.frames = {v: np.stack([_resized(past[v] if past[v] is not None else kept[v], current[v].shape[:2]),
                                   current[v]]) for v in current}
        return obs

    async def serve(self, ready: asyncio.Future | None = None) -> None:
        from websockets.asyncio.server import serve

        batcher = asyncio.create_task(self.batcher.run())
        async with serve(self._handle, self.host, self.port, compression=None, max_size=None,
                         process_request=self._process_request) as server:
            port = server.sockets[0].getsockname()[1]
            print(f"vjepa-wam serve: listening on ws://{self.host}:{port}", flush=True)
            if ready is not None:
                ready.set_result(port)
            try:
                await server.serve_forever()
            finally:
                batcher.cancel()


# -- CLI ------------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vjepa-wam serve", description=__doc__.split("\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt_path", help="world-action training checkpoint (last.ckpt)")
    src.add_argument("--model", help="exported policy folder (vjepa-wam export)")
    ap.add_argument("--config", action="append", default=[],
                    help="the run's YAML config(s): checked against the checkpoint (encoder, views, dims)")
    ap.add_argument("--host", default="127.0.0.1", help="interface to bind (0.0.0.0: every interface)")
    ap.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port)")
    ap.add_argument("--api-key", default=os.environ.get("VJEPA_WAM_API_KEY"),
                    help="require 'Authorization: Api-Key <key>' (default: $VJEPA_WAM_API_KEY, else none)")
    ap.add_argument("--key", action="append", default=[], metavar="NAME=KEY",
                    help="remap an observation key: a view name, 'state' or 'prompt' = the client's key (repeatable)")
    ap.add_argument("--device", default="cpu", help="cpu | cuda")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="inference weights")
    ap.add_argument("--compile", action="store_true", help="torch.compile the repeated blocks")
    ap.add_argument("--call-stride", type=int, default=None,
                    help="control steps between observations of a client sending neither past frames nor 'step' "
                         "(default: the policy's past offset)")
    ap.add_argument("--batch-window-ms", type=float, default=10.0, help="wait for other clients' observations")
    ap.add_argument("--max-batch", type=int, default=32, help="most observations per forward pass")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    return ap


def _spec(policy: WAMPolicy, remaps: Sequence[str]) -> ObservationSpec:
    images, extra = {}, {}
    for item in remaps:
        name, sep, key = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--key {item!r} must look like NAME=KEY (a view name, 'state' or 'prompt')")
        if name in ("state", "prompt"):
            extra[f"{name}_key"] = key
        elif name in policy.views:
            images[name] = key
        else:
            raise ValueError(f"--key {item!r}: {name!r} is none of the views {policy.views}, 'state', 'prompt'")
    return ObservationSpec(policy.views, policy.state_dim, policy.chunk, policy.action_dim, images, **extra)


def load_policy(args: argparse.Namespace, run_config: dict | None = None) -> WAMPolicy:
    """The policy of ``--model`` or ``--ckpt_path`` (checked against the run's ``--config`` YAML when given)."""
    from vjepa_wam.models.inference import InferenceOptions
    from vjepa_wam.serve.config import check_run_config, read_checkpoint
    from vjepa_wam.serve.export import read_export

    options = InferenceOptions(dtype=args.dtype, compile=args.compile)
    config, state = read_export(args.model) if args.model else read_checkpoint(args.ckpt_path)
    if run_config is not None:
        config = check_run_config(config, run_config, " ".join(args.config))
    return WAMPolicy.from_config(config, state, args.device, noise_seed=None, options=options)


def main(argv: Sequence[str] | None = None, run_config: dict | None = None) -> None:
    """``vjepa-wam serve`` (``run_config``: the merged ``--config`` YAML, read by the ``vjepa-wam`` command)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    policy = load_policy(args, run_config)
    server = PolicyServer(policy, _spec(policy, args.key), args.host, args.port, args.api_key, args.call_stride,
                          args.batch_window_ms, args.max_batch)
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        pass
