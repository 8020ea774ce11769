"""The bottom layer: neural-net pieces shared by ``models/`` and ``encoders/`` (RoPE, attention helpers).

Nothing here imports another part of ``vjepa_wam``, so both folders can build on it and depend one way
(``models/`` may import ``encoders/``, never the reverse).
"""
