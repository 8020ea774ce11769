"""Deployment over the network: the openpi-protocol websocket server (``protocol``, ``server``), the client that
evaluates a served policy (``client``) and the robot-side loop over a served policy (``robot``). The policy itself,
its request type, its configuration and its export live in ``vjepa_wam.policy``, which this package depends on.

Nothing is imported here, so ``import vjepa_wam.serve.protocol`` stays light.
"""
