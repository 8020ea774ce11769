"""Deployment: a trained policy as plain parts (``config``), its safetensors export (``export``), the openpi-protocol
websocket server (``protocol``, ``server``) and the client that evaluates a served policy (``client``).

Nothing is imported here, so ``import vjepa_wam.serve.config`` stays light.
"""
