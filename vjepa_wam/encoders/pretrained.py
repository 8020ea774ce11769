"""Tiny encoders pretrained here by their own families' objectives, shipped with the package under ``weights/``.

``weights/<name>.safetensors`` holds an exported encoder's state dict (and the values of its non-persistent
buffers, such as a VAE's latent statistics); ``weights/<name>.json`` is its recipe: the ``base`` registry entry
whose architecture and preprocessing contract it keeps, the objective and its options, the corpus, steps and
seconds, the date, the linear-probe numbers against the random twin, and the weights' ``sha256``.  Every recipe
registers ``<name>`` (``"pretrained": true`` in ``vjepa-wam encoders --json``, same family as its base); building it
loads the shipped weights after checking their sha256 (an explicit ``weights`` path loads that file instead, in the
same format).  ``python -m experiments.encoder_pretrain`` writes both files; the base entries stay the seeded random
variants the tests use.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import torch

from vjepa_wam.encoders import checkpoints as ckpt
from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract
from vjepa_wam.encoders.registry import Builder, EncoderEntry, encoder_entry, register_encoder

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
RECIPE_KEYS = ("name", "base", "objective", "sha256")
FORMAT = "vjepa_wam safetensors: the frozen encoder's state dict + non-persistent buffers ({file})"


def weights_state(encoder: FrozenEncoder) -> dict[str, torch.Tensor]:
    """What ships: the state dict plus every non-persistent buffer, contiguous on the CPU."""
    state = dict(encoder.state_dict())
    state.update({name: buffer for name, buffer in encoder.named_buffers() if name not in state})
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def save_weights(encoder: FrozenEncoder, path: Path) -> str:
    """Writes ``path`` (.safetensors) atomically; returns its sha256."""
    from safetensors.torch import save_file

    from vjepa_wam.core.io import atomic_path, sha256_file

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        save_file(weights_state(encoder), str(tmp))
    return sha256_file(path)


def load_weights(encoder: FrozenEncoder, path: Path) -> None:
    """Strict load of :func:`save_weights`' format: the state dict, then the non-persistent buffers it carries."""
    state = ckpt.read_safetensors(path)
    persistent = set(encoder.state_dict())
    buffers = {
        name: state.pop(name)
        for name in [k for k in state if k not in persistent]
        if name in dict(encoder.named_buffers())
    }
    ckpt.load_strict(encoder, state, path)
    for name, value in buffers.items():
        dict(encoder.named_buffers())[name].copy_(value)


def _builder(base: EncoderEntry, path: Path, sha256: str) -> Builder:
    def build(name: str, contract: PreprocessContract, weights: str | None, **options: object) -> FrozenEncoder:
        encoder = base.builder(name, contract, None, **options)
        if torch.get_default_device().type == "meta":
            return encoder  # parameter counts (``vjepa-wam encoders``): nothing to load
        file = Path(weights) if weights is not None else path
        if weights is None and (not file.is_file() or ckpt.weights_digest(str(file)) != sha256):
            raise ValueError(
                f"encoder {name!r}: {file} is missing or its sha256 differs from {path.with_suffix('.json')}"
                " (a partial checkout or a re-export without its recipe); restore both files together"
            )
        load_weights(encoder, ckpt.resolve_weights(str(file)))
        encoder.weights = str(file)  # what its identity (latent manifests) digests
        return encoder

    return build


def read_recipe(path: Path) -> dict:
    recipe = json.loads(path.read_text())
    missing = [k for k in RECIPE_KEYS if k not in recipe]
    if missing:
        raise ValueError(f"{path}: recipe lacks {missing}")
    if recipe["name"] != path.stem:
        raise ValueError(f"{path}: recipe name {recipe['name']!r} differs from the file name")
    return recipe


def register_recipe(recipe: Mapping, weights: Path) -> EncoderEntry:
    base = encoder_entry(recipe["base"])
    description = (
        f"{base.name} trained on the simulator corpus ({recipe['objective']} objective, {recipe.get('date', '?')})"
    )
    return register_encoder(
        EncoderEntry(
            recipe["name"],
            base.family,
            base.contract,
            _builder(base, weights, recipe["sha256"]),
            FORMAT.format(file=weights.name),
            description,
            pretrained=True,
            default_weights=str(weights),
            tiny=base.tiny,
        )
    )


for _recipe_path in sorted(WEIGHTS_DIR.glob("*.json")):
    _recipe = read_recipe(_recipe_path)
    register_recipe(_recipe, _recipe_path.with_suffix(".safetensors"))
