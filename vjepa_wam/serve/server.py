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
import itertools
import logging
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vjepa_wam.policy import WAMPolicy
from vjepa_wam.policy.policy_config import PolicyConfig, add_embodiment_arguments
from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.serve.protocol import (
    EPISODE_END,
    EPISODE_KEY,
    MAX_IMAGE_SIDE,
    EPISODE_START,
    NOISE_KEY,
    RESET_KEY,
    RESIZE_MODES,
    STEP_KEY,
    STRIDE_KEY,
    FrameHistory,
    ObservationSpec,
    control_message,
    optional_count,
    pad_to_square,
    packb,
    unpackb,
)

log = logging.getLogger("vjepa_wam.serve")


def metadata(policy: WAMPolicy, spec: ObservationSpec, call_stride: int, limits: ServerLimits,
             embodiment: dict[str, Any] | None = None, identity: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a client learns on connect."""
    embodiment = embodiment or {}
    return {
        "server": "vjepa_wam", "protocol": "openpi websocket, msgpack-numpy",
        "views": policy.views, "image_keys": spec.image_keys, "past_image_keys": spec.past_keys,
        "state_key": spec.state_key, "prompt_key": spec.prompt_key, "expected_keys": spec.required_keys,
        "image_size": policy.image_size,
        "image_format": f"(H, W, 3) uint8, each side 1 to {spec.max_image_side} px",
        "image_preprocessing": {
            "resize": limits.resize, "to": [policy.image_size, policy.image_size],
            "how": RESIZE_HOW[limits.resize],
        },
        "state_dim": policy.state_dim, "action_dim": policy.action_dim, "chunk": policy.chunk,
        "action_horizon": policy.chunk, "euler_steps": policy.core.euler_steps,
        "execution_horizon": call_stride,
        "control_hz": embodiment.get("control_hz"), "action_space": embodiment.get("action_space"),
        "gripper": embodiment.get("gripper"),
        "policy_identity": identity or {},
        "past_frame": {
            "offset_steps": policy.past_offset,
            "explicit": "send <image key>_past: the frame offset_steps control steps before the current one",
            "history": f"else the server keeps each connection's frames by '{STEP_KEY}' (the client's control-step "
                       f"counter, 0 at an episode's start) or, without it, '{STRIDE_KEY}' (default {call_stride}) "
                       f"steps per observation; '{RESET_KEY}': true starts an episode",
        },
        "optional_keys": {
            STEP_KEY: "int control step", NOISE_KEY: f"({policy.chunk}, {policy.action_dim}) finite float32",
            EPISODE_KEY: "str: keys the server's per-episode noise of a request without 'noise'",
            RESET_KEY: "bool: this observation starts an episode", STRIDE_KEY: "int >= 1: control steps per call",
            EPISODE_START: "bool (alone: a control message)", EPISODE_END: "bool (alone: a control message)",
        },
        "limits": {"max_message_bytes": limits.max_message_bytes, "max_image_side": spec.max_image_side,
                   "max_connections": limits.max_connections, "max_batch": limits.max_batch},
    }  # fmt: skip


RESIZE_HOW = {
    "stretch": "each frame resized to the encoder's square input, as in training (the aspect ratio is not kept)",
    "pad": "each frame zero-padded to a centred square, then resized (the aspect ratio is kept)",
}


@dataclass
class ServerLimits:
    """What one server accepts.

    Args:
        max_message_bytes: the largest websocket message (a bigger one closes that connection, code 1009).
        max_connections: open connections at most (another handshake is refused with HTTP 503).
        max_batch: most observations per forward pass.
        batch_window_ms: how long an observation waits for other clients' to share its forward pass.
        resize: ``stretch`` (the training data's geometry) or ``pad`` (resize with padding, for other aspect ratios).
    """

    max_message_bytes: int = 256 * 2**20
    max_connections: int = 64
    max_batch: int = 32
    batch_window_ms: float = 10.0
    resize: str = "stretch"

    def __post_init__(self) -> None:
        checks = {"max_message_bytes": self.max_message_bytes >= 1024, "max_connections": self.max_connections >= 1,
                  "max_batch": self.max_batch >= 1, "batch_window_ms": self.batch_window_ms >= 0,
                  "resize": self.resize in RESIZE_MODES}  # fmt: skip
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"server limit {bad[0]}={getattr(self, bad[0])!r} is out of range "
                             f"(max_message_bytes >= 1024, max_connections, max_batch >= 1, batch_window_ms >= 0, "
                             f"resize one of {RESIZE_MODES})")


@dataclass
class _Pending:
    request: PolicyRequest
    future: asyncio.Future


class Batcher:
    """Collects observations from every connection into batched decisions.

    A decision runs in one worker thread (torch releases the GIL while it computes), so the event loop keeps
    answering ``/healthz``, handshakes, metadata and errors meanwhile; the observations that arrive during a
    decision wait in the queue and form the next batch.  If a batched pass fails, each of its observations is
    decided alone, so only the offending one gets the error; a chunk that is not finite is never sent.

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
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vjepa-wam-decide")

    async def submit(self, request: PolicyRequest) -> dict[str, Any]:
        future = asyncio.get_running_loop().create_future()
        self.queue.put_nowait(_Pending(request, future))
        return await future

    async def _collect(self) -> list[_Pending]:
        loop = asyncio.get_running_loop()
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
        return batch

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            self.batches.append(len(batch))
            started = time.monotonic()
            results = await loop.run_in_executor(self.worker, self.answer, [p.request for p in batch])
            timing = {"infer_ms": (time.monotonic() - started) * 1e3, "batch": len(batch)}
            for p, result in zip(batch, results):
                if p.future.done():
                    continue
                if isinstance(result, Exception):
                    p.future.set_exception(result)
                else:
                    p.future.set_result({"actions": result, "server_timing": timing})

    def answer(self, requests: list[PolicyRequest]) -> list[np.ndarray | Exception]:
        """Per request, its (K, A) chunk or the error that only it gets (its noise is drawn once, before: a row
        decided again alone after its batch failed gets the same draw)."""
        noise = self.policy.noise_for(requests)
        if noise is not None:
            requests = [r.replace(noise=n.numpy()) for r, n in zip(requests, noise)]
        try:
            chunks = self.infer(requests)
        except Exception as err:  # noqa: BLE001 -- isolated below, reported to the offending client only
            if len(requests) == 1:
                log.warning("a decision failed: %s: %s", type(err).__name__, err)
                return [err]
            log.warning("a batch of %d failed (%s: %s); deciding each alone", len(requests), type(err).__name__,
                        err)
            return [self.answer([r])[0] for r in requests]
        return [c if np.isfinite(c).all() else
                FloatingPointError("the policy's actions for this observation are not finite; none were sent")
                for c in chunks]  # fmt: skip

    def infer(self, requests: list[PolicyRequest]) -> list[np.ndarray]:
        """One forward pass: (K, A) float32 raw action chunks, one per request (``WAMPolicy.answer``: the flow noise
        is the request's own, else its episode's, drawn by the policy)."""
        policy = self.policy
        pixels = torch.cat([policy.pixels(_video(r, policy.views)) for r in requests])
        return [a.astype(np.float32) for a in policy.answer(requests, pixels)]


def _resized(frame_HWC: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A uint8 frame stretch-resized to ``size`` (bilinear, antialiased); itself when already that size."""
    if frame_HWC.shape[:2] == size:
        return frame_HWC
    x = torch.from_numpy(np.ascontiguousarray(frame_HWC)).permute(2, 0, 1)[None].float()
    x = torch.nn.functional.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return x[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def _video(request: PolicyRequest, views: list[str]) -> torch.Tensor:
    """(1, V, 2, C, H, W) uint8 of one request (every frame at the first view's current size)."""
    size = request.frames[views[0]].shape[1:3]
    clips = [np.stack([_resized(f, size) for f in request.frames[v]]) for v in views]
    return torch.from_numpy(np.stack(clips)).permute(0, 1, 4, 2, 3)[None].contiguous()


class PolicyServer:
    """The websocket server of one policy.

    Args:
        policy: the policy to serve.
        spec: the observation keys and checks.
        host: interface to bind (127.0.0.1: this machine only).
        port: TCP port (0: any free port, printed when listening).
        api_key: when set, clients must send ``Authorization: Api-Key <key>``.
        call_stride: control steps between observations of a client that sends neither past frames, ``step`` nor
            ``replan_steps`` (None: the policy's past offset).
        limits: message size, connections, batching, image resizing.
        embodiment: ``PolicyConfig.embodiment`` (control rate, action space, gripper), for the metadata.
        identity: what is served (``{"kind", "source", "sha256"}``), for the metadata.
    """

    def __init__(self, policy: WAMPolicy, spec: ObservationSpec, host: str = "127.0.0.1", port: int = 8000,
                 api_key: str | None = None, call_stride: int | None = None, limits: ServerLimits | None = None,
                 embodiment: dict[str, Any] | None = None, identity: dict[str, Any] | None = None) -> None:
        self.policy, self.spec, self.host, self.port, self.api_key = policy, spec, host, port, api_key
        self.limits = limits or ServerLimits()
        self.call_stride = call_stride or policy.past_offset
        self.metadata = metadata(policy, spec, self.call_stride, self.limits, embodiment, identity)
        self.batcher = Batcher(policy, self.limits.max_batch, self.limits.batch_window_ms / 1e3)
        self.parser = ThreadPoolExecutor(max_workers=2, thread_name_prefix="vjepa-wam-parse")
        self.connections = 0
        self._serials = itertools.count(1)

    def _process_request(self, connection, request):
        """``/healthz``, the connection cap and the API key, before the websocket handshake."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        sent = request.headers.get("Authorization") or ""
        if self.api_key is not None and not hmac.compare_digest(sent.encode(), f"Api-Key {self.api_key}".encode()):
            log.warning("refused a connection from %s: missing or wrong API key", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong 'Authorization: Api-Key'\n")
        if self.connections >= self.limits.max_connections:
            log.warning("refused a connection from %s: %d open (--max-connections)", connection.remote_address,
                        self.connections)
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"server full: {self.limits.max_connections} connections open\n")
        return None

    async def _handle(self, ws) -> None:
        import websockets

        peer, loop = ws.remote_address, asyncio.get_running_loop()
        log.info("connection from %s", peer)
        history = FrameHistory(self.policy.past_offset, self.call_stride)
        serial = next(self._serials)
        self.connections += 1
        self.batcher.clients += 1
        try:
            await ws.send(packb(self.metadata))
            while True:
                raw = await ws.recv()
                try:  # unpacking, the checks and resizing off the event loop (a frame may be large)
                    episode, obs = await loop.run_in_executor(self.parser, self._message, raw, history, serial)
                except ValueError as err:
                    log.warning("bad observation from %s: %s", peer, err)
                    await ws.send(f"ValueError: {err}")
                    await ws.close(websockets.frames.CloseCode.INTERNAL_ERROR, "bad observation (see previous frame)")
                    return
                if obs is None:
                    await ws.send(packb({"episode": episode}))
                    continue
                try:
                    result = await self.batcher.submit(obs)
                except Exception as err:  # noqa: BLE001 -- reported to this client, logged, the server lives on
                    log.warning("decision failed for %s: %s: %s", peer, type(err).__name__, err)
                    await ws.send(f"{type(err).__name__}: {err}")
                    await ws.close(websockets.frames.CloseCode.INTERNAL_ERROR, "inference failed (see previous frame)")
                    return
                await ws.send(packb(result))
        except websockets.ConnectionClosed:
            pass
        finally:
            self.connections -= 1
            self.batcher.clients -= 1
            log.info("connection from %s closed", peer)

    def _message(self, raw: bytes | str, history: FrameHistory,
                 serial: int = 0) -> tuple[str | None, PolicyRequest | None]:
        """(episode event, request) of a received message of connection ``serial``: a control message has no
        request."""
        if isinstance(raw, str):
            raise ValueError("expected a binary msgpack-numpy frame, got text")
        try:
            message = unpackb(raw)
        except Exception as err:  # noqa: BLE001 -- any undecodable frame is the client's error
            raise ValueError(f"not a msgpack-numpy message ({err})") from err
        episode = control_message(message)
        if episode is not None or (isinstance(message, dict) and set(message) == {STRIDE_KEY}):
            self._negotiate(message, history)
            return episode, None
        return None, self._request(message, history, serial)

    def _negotiate(self, message: dict, history: FrameHistory) -> None:
        stride = optional_count(message, STRIDE_KEY, 1)
        if stride is not None:
            history.call_stride = stride
        if message.get(RESET_KEY) or message.get(EPISODE_START) or message.get(EPISODE_END):
            history.reset()

    def _request(self, message: Any, history: FrameHistory, serial: int) -> PolicyRequest:
        """The checked request of an observation, its past frames supplied (sent, else the connection's history) and
        its episode named (sent, else the connection's current episode)."""
        request = self.spec.parse(message)
        current = {v: request.current(v) for v in self.spec.views}
        past = {v: request.past(v) for v in self.spec.views}
        if self.limits.resize == "pad":
            current = {v: pad_to_square(f) for v, f in current.items()}
            past = {v: None if f is None else pad_to_square(f) for v, f in past.items()}
        if request.stride is not None:
            history.call_stride = request.stride
        if request.first:
            history.reset()
        kept = history.past(current, request.step, request.instruction)
        request.frames = {v: np.stack([_resized(past[v] if past[v] is not None else kept[v], current[v].shape[:2]),
                                       current[v]]) for v in current}
        if not request.episode_id:
            request.episode_id = f"connection {serial} episode {history.episodes}"
        return request

    async def serve(self, ready: asyncio.Future | None = None) -> None:
        from websockets.asyncio.server import serve

        batcher = asyncio.create_task(self.batcher.run())
        try:
            async with serve(self._handle, self.host, self.port, compression=None,
                             max_size=self.limits.max_message_bytes, process_request=self._process_request) as server:
                port = server.sockets[0].getsockname()[1]
                print(f"vjepa-wam serve: listening on ws://{self.host}:{port}", flush=True)
                if ready is not None:
                    ready.set_result(port)
                await server.serve_forever()
        except OSError as err:
            if ready is not None and not ready.done():
                ready.set_exception(err)
            raise ValueError(f"cannot listen on {self.host}:{self.port}: {err.strerror or err} (is another server "
                             "there? choose another --port, or --port 0 for any free one)") from None
        finally:
            batcher.cancel()
            self.batcher.worker.shutdown(wait=False, cancel_futures=True)
            self.parser.shutdown(wait=False, cancel_futures=True)


# -- CLI ------------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vjepa-wam serve", description=__doc__.split("\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", help="exported policy folder (vjepa-wam export): safetensors, checked by its manifest")
    src.add_argument("--ckpt_path", help="world-action training checkpoint (last.ckpt), read with torch.load("
                                         "weights_only=True): no code in it runs")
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
                    help="control steps between observations of a client sending neither past frames, 'step' nor "
                         "'replan_steps' (default: the policy's past offset)")
    ap.add_argument("--resize", default="stretch", choices=RESIZE_MODES,
                    help="stretch: as the training data (default); pad: keep the aspect ratio (zero-pad to square)")
    ap.add_argument("--batch-window-ms", type=float, default=10.0, help="wait for other clients' observations")
    ap.add_argument("--max-batch", type=int, default=32, help="most observations per forward pass")
    ap.add_argument("--max-message-mb", type=float, default=256.0, help="largest websocket message (MiB)")
    ap.add_argument("--max-connections", type=int, default=64, help="open connections at most")
    ap.add_argument("--max-image-side", type=int, default=MAX_IMAGE_SIDE, help="largest accepted image side (px)")
    ap.add_argument("--prompt-cache", type=int, default=256, help="instructions whose embedding is kept (LRU)")
    ap.add_argument("--noise-seed", type=int, default=0,
                    help="seed of the per-episode flow noise of requests that carry no 'noise' (keyed by their "
                         "'episode_id', else by connection and episode)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    add_embodiment_arguments(ap)
    return ap


def _spec(policy: WAMPolicy, remaps: Sequence[str], max_image_side: int = MAX_IMAGE_SIDE) -> ObservationSpec:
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
    return ObservationSpec(policy.views, policy.state_dim, policy.chunk, policy.action_dim, images, **extra,
                           max_image_side=max_image_side)


def load_policy(args: argparse.Namespace, run_config: dict | None = None) -> tuple[WAMPolicy, PolicyConfig, dict]:
    """(policy, its config, its identity) of ``--model`` or ``--ckpt_path`` (checked against the run's ``--config``
    YAML when given)."""
    from vjepa_wam.core.io import sha256_file
    from vjepa_wam.models.inference import InferenceOptions
    from vjepa_wam.policy.policy_config import check_run_config, read_checkpoint, with_embodiment
    from vjepa_wam.policy.export import read_export_with_identity

    options = InferenceOptions(dtype=args.dtype, compile=args.compile)
    if args.model:
        config, state, digest = read_export_with_identity(args.model)
        identity = {"kind": "export", "source": os.path.basename(os.path.normpath(args.model)),
                    "manifest_sha256": digest}
    else:
        config, state = read_checkpoint(args.ckpt_path)
        identity = {"kind": "training checkpoint", "source": os.path.basename(args.ckpt_path),
                    "sha256": sha256_file(args.ckpt_path)}
    if run_config is not None:
        config = check_run_config(config, run_config, " ".join(args.config))
    config = with_embodiment(config, args)
    policy = WAMPolicy.from_config(config, state, args.device, noise_seed=args.noise_seed, options=options,
                                   prompt_cache=args.prompt_cache)
    return policy, config, identity


def check_arguments(args: argparse.Namespace) -> None:
    """Every numeric flag in its range, before anything is loaded (one error naming the flag)."""
    ranges = {"port": (args.port, 0, 65535), "call_stride": (args.call_stride, 1, None),
              "max_batch": (args.max_batch, 1, None), "batch_window_ms": (args.batch_window_ms, 0, None),
              "max_message_mb": (args.max_message_mb, 0.001, None), "max_connections": (args.max_connections, 1, None),
              "max_image_side": (args.max_image_side, 1, None), "prompt_cache": (args.prompt_cache, 1, None),
              "threads": (args.threads, 1, None)}  # fmt: skip
    for name, (value, low, high) in ranges.items():
        if value is not None and (value < low or (high is not None and value > high)):
            bound = f"{low} to {high}" if high is not None else f">= {low}"
            raise ValueError(f"--{name.replace('_', '-')} must be {bound}, got {value}")
    if args.model and not os.path.isdir(args.model):
        raise FileNotFoundError(f"--model {args.model}: no such folder (an export of `vjepa-wam export`)")


def is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


def main(argv: Sequence[str] | None = None, run_config: dict | None = None) -> None:
    """``vjepa-wam serve`` (``run_config``: the merged ``--config`` YAML, read by the ``vjepa-wam`` command)."""
    args = build_parser().parse_args(argv)
    check_arguments(args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not is_loopback(args.host) and not args.api_key:
        log.warning("binding %s without --api-key: anyone who reaches this machine can drive the robot; set "
                    "--api-key (or $VJEPA_WAM_API_KEY)", args.host)
    if args.threads:
        torch.set_num_threads(args.threads)
    policy, config, identity = load_policy(args, run_config)
    limits = ServerLimits(int(args.max_message_mb * 2**20), args.max_connections, args.max_batch,
                          args.batch_window_ms, args.resize)
    server = PolicyServer(policy, _spec(policy, args.key, args.max_image_side), args.host, args.port, args.api_key,
                          args.call_stride, limits, config.embodiment, identity)
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        pass
