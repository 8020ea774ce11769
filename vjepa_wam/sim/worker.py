"""Rollout workers: one simulator per subprocess, driven over pipes by the evaluation loop.

The parent starts ``python -m vjepa_wam.sim.worker`` with any interpreter (a suite may need its own
robosuite), so the wire format carries only builtins and numpy arrays flattened to (dtype, shape, bytes):
nothing depends on unpickling numpy or torch objects across versions.  Messages are length-prefixed
pickles (protocol 4) on the worker's stdin/stdout; inside the worker, file descriptor 1 is pointed at
stderr first so prints from simulator libraries cannot corrupt the stream.

Parent -> worker: ``{"cmd": "episode", "target", "env_kwargs", "episode", "record_video", "video_fps", "control"}``
(``control``: a ``vjepa_wam.control.ControlConfig`` as a dict), ``{"cmd": "actions", "actions": (K, A)}``,
``{"cmd": "spec", "target", "env_kwargs"}`` (answered with ``{"type": "spec", "spec": EnvSpec fields}``),
``{"cmd": "close"}``.
Worker -> parent: ``{"type": "request", "views", "request"}`` (``request``: a
``vjepa_wam.policy.request.PolicyRequest`` in its wire form, ``to_dict()`` with openpi's keys for ``views``, the
simulator's cameras in order), then finally
``{"type": "result", "success", "steps", "reason", "instruction", "seconds", "video", "jerk"}`` or
``{"type": "error", "stage", "error"}`` (``stage`` ``env``: the simulator could not be built; ``episode``: the
simulator or the episode loop raised, e.g. on a malformed action chunk; the worker drops its env and stays usable).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import selectors
import signal
import struct
import subprocess
import sys
import time
import traceback
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

_HEADER = struct.Struct("<Q")
_ND = "__ndarray__"
_GL_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8); d = mujoco.MjData(m); mujoco.mj_forward(m, d)\n"
    "r.update_scene(d); r.render(); r.close()\n"
)


# -- wire format --------------------------------------------------------------------------------------
def _to_wire(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        return {_ND: (array.dtype.str, list(array.shape), array.tobytes())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {str(k): _to_wire(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_wire(v) for v in obj]
    return obj


def _from_wire(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _ND in obj and len(obj) == 1:
            dtype, shape, data = obj[_ND]
            return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()
        return {k: _from_wire(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_wire(v) for v in obj]
    return obj


def encode(message: Mapping[str, Any]) -> bytes:
    """One framed message: 8-byte little-endian length + pickle of builtins."""
    payload = pickle.dumps(_to_wire(message), protocol=4)
    return _HEADER.pack(len(payload)) + payload


def decode(payload: bytes) -> dict[str, Any]:
    return _from_wire(pickle.loads(payload))


def _read_exact(stream: BinaryIO, n: int) -> bytes:
    chunks, remaining = [], n
    while remaining:
        chunk = stream.read(remaining)
        if not chunk:
            raise EOFError("pipe closed")
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)


def read_message(stream: BinaryIO) -> dict[str, Any]:
    (length,) = _HEADER.unpack(_read_exact(stream, _HEADER.size))
    return decode(_read_exact(stream, length))


# -- the worker process ---------------------------------------------------------------------------------
class _Closed(Exception):
    """The parent asked the worker to exit (possibly in the middle of an episode)."""


class _Worker:
    """The loop inside the subprocess: owns one simulator, rebuilt when an episode needs other kwargs."""

    def __init__(self, commands: BinaryIO, replies: BinaryIO) -> None:
        self.commands, self.replies = commands, replies
        self.env: Any = None
        self.env_key = ""

    def send(self, message: Mapping[str, Any]) -> None:
        self.replies.write(encode(message))
        self.replies.flush()

    def _env_for(self, target: str, env_kwargs: Mapping[str, Any]) -> Any:
        from vjepa_wam.sim.base import load_target

        key = json.dumps([target, env_kwargs], sort_keys=True, default=str)
        if key != self.env_key:
            self.drop_env()
            self.env = load_target(target)(**env_kwargs)
            self.env_key = key
        return self.env

    def drop_env(self) -> None:
        if self.env is not None:
            env, self.env, self.env_key = self.env, None, ""
            env.close()

    def act(self, request: Any) -> np.ndarray:
        from vjepa_wam.policy.request import PolicyRequest, WireKeys

        keys = WireKeys(tuple(request.frames))
        wire = request.to_dict(keys)
        PolicyRequest.from_dict(wire, keys)  # a malformed request fails its episode here, not the evaluation
        self.send({"type": "request", "views": list(keys.views), "request": wire})
        reply = read_message(self.commands)
        if reply.get("cmd") == "close":
            raise _Closed
        if reply.get("cmd") != "actions":
            raise RuntimeError(f"worker expected an 'actions' message, got {reply.get('cmd')!r}")
        return reply["actions"]

    def run_one(self, message: Mapping[str, Any]) -> None:
        from vjepa_wam.control import ControlConfig
        from vjepa_wam.sim.base import EpisodeSpec, run_episode

        start = time.monotonic()
        episode = EpisodeSpec.from_dict(message["episode"])
        try:
            env = self._env_for(message["target"], {**message["env_kwargs"], **episode.env_kwargs})
        except Exception:  # noqa: BLE001 - the simulator could not be built: an infrastructure failure
            self.drop_env()
            self.send({"type": "error", "stage": "env", "error": traceback.format_exc(limit=8)})
            return
        try:
            stride = max(1, round(env.spec.fps / message.get("video_fps", env.spec.fps)))
            outcome = run_episode(env, episode, self.act, record_video=bool(message.get("record_video")),
                                  video_stride=stride, control=ControlConfig.from_dict(message.get("control")))
        except (EOFError, BrokenPipeError, _Closed):
            raise
        except Exception:  # noqa: BLE001 - any simulator error fails this episode, not the worker
            self.drop_env()
            self.send({"type": "error", "stage": "episode", "error": traceback.format_exc(limit=8)})
            return
        self.send({"type": "result", "success": outcome.success, "steps": outcome.steps, "reason": outcome.reason,
                   "instruction": outcome.instruction, "seconds": time.monotonic() - start,
                   "video": outcome.video_THWC, "jerk": outcome.jerk})

    def send_spec(self, message: Mapping[str, Any]) -> None:
        """Builds the simulator (kept for the episodes that follow) and sends its :class:`EnvSpec`."""
        try:
            env = self._env_for(message["target"], message["env_kwargs"])
        except Exception:  # noqa: BLE001 - reported to the parent, like an episode's simulator
            self.drop_env()
            self.send({"type": "error", "stage": "env", "error": traceback.format_exc(limit=8)})
            return
        self.send({"type": "spec", "spec": dataclasses.asdict(env.spec)})

    def serve(self) -> None:
        try:
            while True:
                message = read_message(self.commands)
                if message["cmd"] == "close":
                    break
                if message["cmd"] == "spec":
                    self.send_spec(message)
                    continue
                if message["cmd"] != "episode":
                    raise RuntimeError(f"worker got unexpected command {message['cmd']!r}")
                self.run_one(message)
        except (EOFError, BrokenPipeError, _Closed):
            pass  # the parent went away or asked us to stop
        finally:
            self.drop_env()


def main() -> None:
    """Entry point of ``python -m vjepa_wam.sim.worker``: protocol on stdin/stdout, logs on stderr."""
    replies = os.fdopen(os.dup(1), "wb")
    commands = os.fdopen(os.dup(0), "rb")
    os.dup2(2, 1)  # library prints now go to the log, not into the protocol stream
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)  # nothing may consume protocol bytes through input()
    sys.stdout = sys.stderr
    _Worker(commands, replies).serve()
    replies.close()


# -- the parent side --------------------------------------------------------------------------------------
@lru_cache(maxsize=8)
def select_gl_backend(python: str) -> str:
    """``MUJOCO_GL`` for workers: the user's choice, else EGL if it renders with ``python``, else OSMesa."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    try:
        probe = subprocess.run([python, "-c", _GL_PROBE], env=env, capture_output=True, timeout=120,
                               check=False)
        return "egl" if probe.returncode == 0 else "osmesa"
    except (OSError, subprocess.TimeoutExpired):
        return "osmesa"


def worker_environment(python: str) -> dict[str, str]:
    """Environment of a worker: GL backend, and an import path that finds this package (and, for the
    trainer's own interpreter, everything the trainer can import, like multiprocessing's spawn)."""
    env = dict(os.environ)
    gl = select_gl_backend(python)
    env["MUJOCO_GL"] = gl
    env["PYOPENGL_PLATFORM"] = gl
    package_root = str(Path(__file__).resolve().parents[2])
    paths = [p for p in sys.path if p] if python == sys.executable else [package_root]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys([package_root, *paths]))
    return env


class WorkerDied(RuntimeError):
    """The worker process exited or closed its pipe."""


class WorkerProcess:
    """Parent-side handle of one worker subprocess, started lazily.

    Args:
        python: interpreter for the worker (None: the trainer's own).
        log_path: file receiving the worker's stderr (appended).
    """

    def __init__(self, python: str | None, log_path: Path) -> None:
        self.python = python or sys.executable
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self._buffer = bytearray()

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen([self.python, "-m", "vjepa_wam.sim.worker"], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=log, env=worker_environment(self.python))
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._buffer.clear()

    def send(self, message: Mapping[str, Any]) -> None:
        if not self.alive:
            raise WorkerDied(self.describe_exit() if self.proc is not None else "worker not started")
        assert self.proc is not None and self.proc.stdin is not None
        try:
            self.proc.stdin.write(encode(message))
            self.proc.stdin.flush()
        except OSError as err:  # BrokenPipeError: it died since the check
            raise WorkerDied(self.describe_exit()) from err

    def fileno(self) -> int:
        assert self.proc is not None and self.proc.stdout is not None
        return self.proc.stdout.fileno()

    def poll_message(self) -> dict[str, Any] | None:
        """Reads what is available; returns a complete message or None.  Raises WorkerDied on EOF."""
        while True:
            message = self._take_message()
            if message is not None:
                return message
            try:
                chunk = os.read(self.fileno(), 1 << 20)
            except BlockingIOError:
                return None
            if not chunk:
                raise WorkerDied(self.describe_exit())
            self._buffer.extend(chunk)

    def _take_message(self) -> dict[str, Any] | None:
        if len(self._buffer) < _HEADER.size:
            return None
        (length,) = _HEADER.unpack_from(self._buffer)
        if len(self._buffer) < _HEADER.size + length:
            return None
        payload = bytes(self._buffer[_HEADER.size:_HEADER.size + length])
        del self._buffer[:_HEADER.size + length]
        return decode(payload)

    def describe_exit(self) -> str:
        code = None
        if self.proc is not None:
            try:
                code = self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                code = None
        tail = ""
        if self.log_path.exists():
            lines = self.log_path.read_text(errors="replace").strip().splitlines()[-4:]
            tail = " | ".join(line.strip() for line in lines)[-400:]
        return f"worker exited with code {code}" + (f"; log tail: {tail}" if tail else "")

    def kill(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass
        self.proc = None

    def close(self, timeout_s: float = 30.0) -> None:
        """Asks the worker to exit (it closes its simulator), killing it after ``timeout_s``."""
        if self.alive:
            try:
                self.send({"cmd": "close"})
                assert self.proc is not None and self.proc.stdin is not None
                self.proc.stdin.close()  # EOF for a worker that is not reading commands right now
                self.proc.wait(timeout=timeout_s)
            except (WorkerDied, OSError, subprocess.TimeoutExpired):
                pass
        self.kill()


if __name__ == "__main__":
    main()


def query_env_spec(target: str, env_kwargs: Mapping[str, Any], python: str | None, log_path: Path,
                   timeout_s: float = 600.0) -> dict[str, Any]:
    """The fields of the ``EnvSpec`` of ``target(**env_kwargs)``, built in a worker of ``python`` that then exits.

    Raises RuntimeError naming the target when the simulator cannot be built, the worker dies or does not answer.
    """
    worker = WorkerProcess(python, log_path)
    worker.start()
    message = None
    try:
        worker.send({"cmd": "spec", "target": target, "env_kwargs": dict(env_kwargs)})
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as selector:
            selector.register(worker.fileno(), selectors.EVENT_READ)
            while message is None and time.monotonic() < deadline:
                if selector.select(timeout=max(deadline - time.monotonic(), 0.0)):
                    message = worker.poll_message()
    except WorkerDied as err:
        raise RuntimeError(f"{target}: the worker asked for the simulator's spec died: {err}") from err
    finally:
        worker.close()
    if message is None:
        raise RuntimeError(f"{target}: no simulator spec within {timeout_s:.0f}s (worker log: {log_path})")
    if message.get("type") != "spec":
        error = str(message.get("error", message)).strip().splitlines()[-1]
        raise RuntimeError(f"{target}: the simulator could not be built: {error}")
    return message["spec"]
