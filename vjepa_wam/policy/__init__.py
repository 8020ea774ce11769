"""The trained policy: :class:`WAMPolicy` (``policy``), its plain configuration :class:`PolicyConfig`
(``policy_config``, built from a training checkpoint or an export) and the safetensors export (``export``).

``vjepa_wam.serve`` (the websocket server and client) depends on this package, never the reverse.
"""

from vjepa_wam.policy.policy import EpisodeNoise, WAMPolicy
from vjepa_wam.policy.policy_config import PolicyConfig

__all__ = ["EpisodeNoise", "PolicyConfig", "WAMPolicy"]
