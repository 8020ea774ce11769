"""Clients of a served policy: :class:`PolicyClient`, the robot side's, and :class:`RemotePolicy`, the simulators'.

:class:`PolicyClient` has openpi-client's interface (``infer(obs) -> {"actions": ...}``, ``get_server_metadata()``,
``reset()``) and needs only numpy, msgpack and websockets (importing this module pulls nothing heavier: no torch),
so it runs in a robot's own environment, numpy < 2 included.  It reconnects when the connection drops, declares
its replanning stride, and starts each episode explicitly (``reset()``), so that the server's frame history never
carries one episode's frames into the next.

    client = PolicyClient("ws://robot-server:8000", api_key=KEY, replan_steps=5)
    client.reset()                                   # at each episode's start
    actions = client.infer(observation)["actions"]   # (chunk, action_dim) float32

:class:`RemotePolicy` implements the simulators' ``Policy`` over openpi's protocol (it draws the flow noise with
torch, imported only when it is built).  Each request of a round goes over its own connection, all sent before
any answer is read, so the server batches
the round as the in-process evaluator does.  Requests carry their past frames explicitly (``<image key>_past``)
and the flow noise of their episode (:class:`vjepa_wam.policy.EpisodeNoise`, drawn here in the same order as
in-process), so a remote evaluation reproduces an in-process one episode for episode.

    python -m vjepa_wam.sim.evaluate run --suite demo --policy ws://127.0.0.1:8000 --out results/remote.jsonl
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from vjepa_wam.policy.request import PolicyRequest, WireKeys
from vjepa_wam.serve.protocol import RESET_KEY, STEP_KEY, STRIDE_KEY, packb, unpackb

log = logging.getLogger("vjepa_wam.serve.client")


class ServerError(RuntimeError):
    """The server refused an observation (its message says why); the connection is reopened at the next call."""


class PolicyClient:
    """One connection to ``vjepa-wam serve`` (or any openpi policy server), reopened when it drops.

    Args:
        url: ``ws://HOST:PORT``.
        api_key: sent as ``Authorization: Api-Key <key>`` (default: ``$VJEPA_WAM_API_KEY``, else none).
        replan_steps: control steps between this client's observations (None: the server's default); sent on
            every (re)connect, so that a client sending no ``step`` still gets the right past frame.
        timeout_s: longest wait for the server at connect and for one answer.
        retries: reconnect attempts when the connection drops (each waits ``retry_wait_s``, doubling).
        retry_wait_s: the first wait between attempts.
    """

    def __init__(self, url: str, api_key: str | None = None, replan_steps: int | None = None,
                 timeout_s: float = 60.0, retries: int = 5, retry_wait_s: float = 0.5) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"policy url {url!r} must start with ws:// or wss://")
        if replan_steps is not None and replan_steps < 1:
            raise ValueError(f"replan_steps must be >= 1, got {replan_steps}")
        self.url, self.replan_steps, self.timeout_s = url, replan_steps, timeout_s
        self.retries, self.retry_wait_s = retries, retry_wait_s
        self.api_key = api_key if api_key is not None else os.environ.get("VJEPA_WAM_API_KEY")
        self.reconnects = 0
        self._conn: Any = None
        self._metadata: dict = {}
        self._open()

    def _open(self) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            conn = connect(self.url, compression=None, max_size=None, additional_headers=headers,
                           open_timeout=self.timeout_s)
        except OSError as err:
            raise ConnectionError(f"no policy server at {self.url} ({err})") from err
        self._conn, self._metadata = conn, unpackb(conn.recv(timeout=self.timeout_s))
        if self.replan_steps is not None:
            self._exchange({STRIDE_KEY: int(self.replan_steps)})

    def _reopen(self) -> None:
        """Reconnect, waiting ``retry_wait_s`` (doubling) between at most ``retries`` attempts."""
        self.close()
        wait = self.retry_wait_s
        for attempt in range(self.retries + 1):
            try:
                self._open()
                self.reconnects += 1
                return
            except (ConnectionError, OSError, TimeoutError) as err:
                if attempt == self.retries:
                    raise ConnectionError(f"lost the policy server at {self.url}: {self.retries} reconnects "
                                          f"failed ({err})") from err
                log.warning("policy server %s unreachable (%s); retrying in %.1f s", self.url, err, wait)
                time.sleep(wait)
                wait *= 2

    def _exchange(self, message: dict) -> dict:
        """Send one message and return its answer (raises :class:`ServerError` for a refusal)."""
        self.send(message)
        return self.receive()

    def send(self, message: dict) -> None:
        if self._conn is None:
            self._reopen()
        self._conn.send(packb(message))

    def receive(self) -> dict:
        reply = self._conn.recv(timeout=self.timeout_s)
        if isinstance(reply, str):  # the server's refusal; it closes the connection
            self.close()
            raise ServerError(f"policy server {self.url}: {reply}")
        return unpackb(reply)

    def get_server_metadata(self) -> dict:
        return self._metadata

    @property
    def keys(self) -> WireKeys | None:
        """The server's key table (from its metadata); None for a server that announces none (a request is then
        sent in openpi's keys, its cameras in order)."""
        return WireKeys.from_metadata(self._metadata) if "views" in self._metadata else None

    def infer(self, obs: dict | PolicyRequest) -> dict:
        """The server's answer to one observation (openpi's dict, or a :class:`PolicyRequest`, sent in the server's
        keys), ``{"actions": (K, A) float32, "server_timing": ...}``; a dropped connection is reopened and the
        observation sent again (the server's frame history then starts afresh)."""
        from websockets.exceptions import ConnectionClosed

        if isinstance(obs, PolicyRequest):
            obs = obs.to_dict(self.keys)
        try:
            return self._exchange(obs)
        except (ConnectionClosed, OSError) as err:
            log.warning("connection to %s lost (%s); reconnecting", self.url, err)
            self._reopen()
            return self._exchange(obs)

    def reset(self) -> None:
        """Start an episode: the server forgets this connection's earlier frames."""
        from websockets.exceptions import ConnectionClosed

        try:
            self._exchange({RESET_KEY: True})
        except (ConnectionClosed, OSError):
            self._reopen()  # a fresh connection has no history: the episode starts anyway

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def with_step(obs: dict, step: int) -> dict:
    """``obs`` with the control-step counter the server keys its frame history by (0 at an episode's start)."""
    return {**obs, STEP_KEY: int(step)}


class RemotePolicy:
    """A ``vjepa_wam.sim.base.Policy`` answered by ``vjepa-wam serve`` (or any server of the same metadata).

    Args:
        url: ``ws://HOST:PORT``.
        api_key: sent as ``Authorization: Api-Key <key>`` (default: ``$VJEPA_WAM_API_KEY``, else none).
        noise_seed: seed of the per-episode flow noise sent with each request (None: the server draws it).
        timeout_s: longest wait for one answer.
    """

    def __init__(self, url: str, api_key: str | None = None, noise_seed: int | None = 0,
                 timeout_s: float = 600.0) -> None:
        from vjepa_wam.policy import EpisodeNoise

        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"policy url {url!r} must start with ws:// or wss://")
        self.url, self.timeout_s = url, timeout_s
        self.api_key = api_key if api_key is not None else os.environ.get("VJEPA_WAM_API_KEY")
        self._connections: list[PolicyClient] = []
        self.metadata = self._connect().get_server_metadata()
        meta = self.metadata
        self.views, self.keys = meta["views"], WireKeys.from_metadata(meta)
        self.noise = None if noise_seed is None else EpisodeNoise(noise_seed, (meta["chunk"], meta["action_dim"]))

    def _connect(self) -> PolicyClient:
        client = PolicyClient(self.url, self.api_key, timeout_s=self.timeout_s, retries=0)
        self._connections.append(client)
        return client

    def observation(self, request: PolicyRequest, noise_KA: np.ndarray | None) -> dict[str, Any]:
        """The wire form of a request in the server's keys, with ``noise_KA`` (its episode's noise) when given."""
        return (request if noise_KA is None else request.replace(noise=noise_KA)).to_dict(self.keys)

    def act(self, requests: Sequence) -> list[np.ndarray]:
        if not requests:
            return []
        while len(self._connections) < len(requests):
            self._connect()
        ids, first = [r.episode_id for r in requests], [r.first for r in requests]
        noise = self.noise.draw(ids, first).numpy() if self.noise is not None else None
        conns = self._connections[: len(requests)]
        for i, (conn, request) in enumerate(zip(conns, requests)):
            conn.send(self.observation(request, None if noise is None else noise[i]))
        return [np.asarray(conn.receive()["actions"]) for conn in conns]

    def close(self) -> None:
        for conn in self._connections:
            conn.close()
        self._connections = []
