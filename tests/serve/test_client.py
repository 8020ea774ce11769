"""Remote evaluation's entry points refuse what cannot work with one clear error, before any rollout."""

from __future__ import annotations

import socket

import pytest

from vjepa_wam.callbacks.rollout_eval import RolloutEvaluation
from vjepa_wam.serve.client import RemotePolicy
from vjepa_wam.sim.evaluate import load_policy


def test_urls_are_checked():
    with pytest.raises(ValueError, match="policy_url='http://x:1' must start with ws://"):
        RolloutEvaluation(policy_url="http://x:1")
    with pytest.raises(ValueError, match="must start with ws:// or wss://"):
        RemotePolicy("localhost:8000")
    with pytest.raises(ValueError, match="'package.module:factory' or 'ws://HOST:PORT'"):
        load_policy("nonsense", {})


def test_no_server_is_a_connection_error_naming_the_url():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectionError, match=f"no policy server at ws://127.0.0.1:{port}"):
        load_policy(f"ws://127.0.0.1:{port}", {"timeout_s": 5})
