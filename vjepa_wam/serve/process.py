"""``vjepa-wam serve`` in a subprocess: started on a free port, waited for until it listens, stopped on exit.

    with serve_subprocess(["--ckpt_path", "last.ckpt", "--config", "run.yaml"], Path("server.log")) as server:
        client = PolicyClient(f"ws://127.0.0.1:{server.port}")

The server's log (stderr) goes to ``log``; its one stdout line, ``vjepa-wam serve: listening on ws://HOST:PORT``,
gives the port.  On leaving the block, also on an error inside it, the server gets SIGINT (its clean shutdown: the
event loop and worker threads end) and is killed if it has not exited after ``stop_s``.
"""

from __future__ import annotations

import contextlib
import re
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

LISTENING = re.compile(r"listening on ws://[^\s:]+:(\d+)")


class Served(NamedTuple):
    """A listening server: its port, and its process id (for memory readings)."""

    port: int
    pid: int


@contextlib.contextmanager
def serve_subprocess(args: Sequence[str], log: Path, timeout_s: float = 600.0, stop_s: float = 30.0,
                     env: Mapping[str, str] | None = None, cwd: Path | None = None) -> Iterator[Served]:
    """Runs ``python -m vjepa_wam serve --port 0 ARGS`` and yields its port and pid once it listens.

    Args:
        args: the serve command's arguments (``--port`` is 0: any free port).
        log: file receiving the server's stderr (appended).
        timeout_s: longest wait for the server to listen (it loads the policy first).
        stop_s: longest wait for a clean exit after SIGINT before it is killed.
        env: the server's environment (None: this one's).
        cwd: the server's working folder (None: this one's).
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "vjepa_wam", "serve", *args, "--port", "0"]
    with open(log, "a") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env, cwd=cwd)
    try:
        yield Served(_port(proc, log, timeout_s), proc.pid)
    finally:
        _stop(proc, stop_s)


def _port(proc: subprocess.Popen, log: Path, timeout_s: float) -> int:
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(proc.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            if selector.select(timeout=min(1.0, max(deadline - time.monotonic(), 0.0))):
                line = proc.stdout.readline()
                match = LISTENING.search(line)
                if match:
                    return int(match.group(1))
                if not line and proc.poll() is not None:
                    break  # stdout closed: the server exited
            elif proc.poll() is not None:
                break
    tail = log.read_text()[-3000:] if log.is_file() else ""
    exited = proc.poll() is not None
    state = f"exited with status {proc.returncode}" if exited else f"was not listening after {timeout_s:.0f} s"
    raise RuntimeError(f"`vjepa-wam serve` {state} (its log, {log}):\n{tail}")


def _stop(proc: subprocess.Popen, stop_s: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=stop_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()
