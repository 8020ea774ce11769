"""Drives a served policy with ``vjepa_wam.serve.client.PolicyClient`` and ``RobotLoop`` from openpi-client's
interpreter (numpy < 2, no torch), run with ``PYTHONPATH=<repo>``.

    <client venv>/bin/python light_client_script.py PORT   -> one JSON object on stdout
"""

from __future__ import annotations

import json
import sys

import numpy as np

from vjepa_wam.control.config import ControlConfig
from vjepa_wam.serve.robot import RobotLoop
from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.serve.client import PolicyClient, ServerError, with_step

URL = f"ws://127.0.0.1:{int(sys.argv[1])}"
rng = np.random.default_rng(0)
out: dict = {"numpy": np.__version__}


def observation(seed: int) -> dict:
    r = np.random.default_rng(seed)
    return {"observation/image": r.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "observation/wrist_image": r.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "observation/state": r.normal(size=8).astype(np.float32), "prompt": "put the bowl on the plate"}


client = PolicyClient(URL, replan_steps=4)
meta = client.get_server_metadata()
out["identity"] = meta["policy_identity"]
noise = rng.normal(size=(meta["chunk"], meta["action_dim"])).astype(np.float32)
episode1 = [client.infer({**with_step(observation(i), 4 * i), "noise": noise})["actions"] for i in range(3)]
# episode 2 on the same connection, no step: after a reset it must equal a fresh connection's first decision
client.reset()
second = client.infer({**observation(10), "noise": noise})["actions"]
fresh = PolicyClient(URL).infer({**observation(10), "noise": noise})["actions"]
no_reset = PolicyClient(URL)
no_reset.infer({**observation(2), "noise": noise})
leaked = no_reset.infer({**observation(10), "noise": noise})["actions"]  # episode 1's frame as its past frame
out["after_reset_max_diff"] = float(np.abs(second - fresh).max())
out["without_reset_max_diff"] = float(np.abs(leaked - fresh).max())
try:
    client.infer({**observation(0), "noise": np.full_like(noise, np.nan)})
    out["nan_noise"] = "accepted"
except ServerError as err:
    out["nan_noise"] = str(err)
out["after_refusal"] = list(client.infer(observation(1))["actions"].shape)  # the connection reopened
out["reconnects"] = client.reconnects



def robot_observation(seed: int) -> PolicyRequest:
    """What a robot observes: the current frame of each view, its state, the instruction."""
    r = np.random.default_rng(seed)
    frames = {v: r.integers(0, 256, (64, 64, 3), dtype=np.uint8) for v in ("agentview", "wrist")}
    return PolicyRequest(frames, r.normal(size=8).astype(np.float32), "put the bowl on the plate")


sent: list = []
loop = RobotLoop.connect(URL, ControlConfig(mode="sync"), exec_steps=4, control_hz=50.0,
                         observe=lambda: robot_observation(len(sent)), send=sent.append)
stats = loop.run(12)
out["robot"] = {"steps": stats.steps, "requests": stats.requests, "finite": bool(np.isfinite(np.stack(sent)).all())}
out["torch_imported"] = "torch" in sys.modules
print(json.dumps(out))
