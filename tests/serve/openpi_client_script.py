"""Drives a served policy with openpi-client 0.1.2, from openpi-client's own interpreter (numpy < 2, no vjepa_wam).

    <openpi venv>/bin/python openpi_client_script.py PORT API_KEY   -> one JSON object on stdout

Run by tests/serve/test_server.py, as a robot- or simulator-side process would.
"""

from __future__ import annotations

import json
import sys
import threading

import numpy as np
from openpi_client import websocket_client_policy

PORT, KEY = int(sys.argv[1]), sys.argv[2]
rng = np.random.default_rng(0)


def client(api_key: str | None = KEY) -> websocket_client_policy.WebsocketClientPolicy:
    return websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=PORT, api_key=api_key)


def libero(size: int = 224, prompt: str = "put the bowl on the plate") -> dict:
    """An openpi LIBERO example observation: 224 px third-person and wrist images, 8-d state, prompt."""
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8).astype(np.float32),
        "prompt": prompt,
    }


def error_of(obs: dict) -> str:
    try:
        client().infer(obs)
    except RuntimeError as err:
        return str(err)
    return ""


out: dict = {}
policy = client()
meta = policy.get_server_metadata()
out["metadata"] = {k: meta[k] for k in ("views", "chunk", "action_dim", "state_dim", "image_size", "expected_keys",
                                        "past_image_keys")}
first = policy.infer(libero())
out["actions"] = {"shape": list(first["actions"].shape), "dtype": str(first["actions"].dtype),
                  "finite": bool(np.isfinite(first["actions"]).all())}
out["other_size_shape"] = list(policy.infer(libero(size=96))["actions"].shape)

no_state = libero()
del no_state["observation/state"]
out["errors"] = {
    "no_state": error_of(no_state),
    "short_state": error_of({**libero(), "observation/state": np.zeros(7, np.float32)}),
    "float_image": error_of({**libero(), "observation/image": np.zeros((224, 224, 3), np.float32)}),
}
out["served_after_errors"] = bool(np.isfinite(client().infer(libero())["actions"]).all())
try:
    client(api_key=None)
    out["no_key"] = "connected"
except Exception as err:  # noqa: BLE001 -- the handshake is refused (HTTP 401)
    out["no_key"] = f"{type(err).__name__}: {err}"

# the past frame: kept by the server per connection (steps 0 and 4) == sent explicitly
noise = rng.normal(size=(meta["chunk"], meta["action_dim"])).astype(np.float32)
step0, step4 = libero(), libero()
history = client()
history.infer({**step0, "step": 0, "noise": noise})
kept = history.infer({**step4, "step": 4, "noise": noise})["actions"]
explicit = client().infer({**step4, "noise": noise, "observation/image_past": step0["observation/image"],
                           "observation/wrist_image_past": step0["observation/wrist_image"]})["actions"]
out["past_frame_max_diff"] = float(np.abs(kept - explicit).max())

# several clients at once share forward passes, and a row's actions do not depend on its batch
obs = [{**libero(), "noise": noise} for _ in range(3)]
alone = [client().infer(o)["actions"] for o in obs]
clients, results, batches = [client() for _ in obs], [None] * len(obs), []


def run(i: int) -> None:
    for _ in range(5):
        reply = clients[i].infer(obs[i])
        results[i] = reply["actions"]
        batches.append(reply["server_timing"]["batch"])


threads = [threading.Thread(target=run, args=(i,)) for i in range(len(obs))]
for t in threads:
    t.start()
for t in threads:
    t.join()
out["max_batch"] = max(batches)
out["batched_max_diff"] = max(float(np.abs(a - r).max()) for a, r in zip(alone, results))
print(json.dumps(out))
