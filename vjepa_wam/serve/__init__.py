"""Deployment over the network: the openpi-protocol websocket server (``protocol``, ``server``) and the client that
evaluates a served policy (``client``). The policy itself, its configuration and its export live in
``vjepa_wam.policy``, which this package depends on.

Nothing is imported here, so ``import vjepa_wam.serve.protocol`` stays light.
"""
