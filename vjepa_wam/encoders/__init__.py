"""Frozen visual encoders behind one registry: V-JEPA 2 / 2.1, DINOv2 / v3, WAN2.2 VAE, InternVideo 2 / 3.

``build_encoder(name, weights)`` returns a :class:`FrozenEncoder` with the paper's two calls
(``encode_context``, ``encode_targets``); the entry's :class:`PreprocessContract` fixes resolution,
normalization, frames per tubelet and grid for every stage.
"""

from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract, TubeletEncoder
from vjepa_wam.encoders.registry import (
    EncoderEntry,
    build_encoder,
    describe_encoders,
    encoder_entry,
    list_encoders,
    parameter_count,
    register_encoder,
    tiny_encoders,
)

__all__ = [
    "EncoderEntry",
    "FrozenEncoder",
    "PreprocessContract",
    "TubeletEncoder",
    "build_encoder",
    "describe_encoders",
    "encoder_entry",
    "list_encoders",
    "parameter_count",
    "register_encoder",
    "tiny_encoders",
]
