"""The frozen visual encoder registry: one entry per name, each owning its preprocessing contract.

Names follow timm's ``family_arch`` style (``vjepa2_1_vitl16``, ``dinov2_vitl14``, ``wan2_2_vae``) and a
tiny random variant of every family sits beside the real entries.  Family modules register their entries
at import; they are imported on first use, and heavy backends (timm, transformers, diffusers) only inside
the builders, so ``import vjepa_wam.encoders`` stays light.

Every build runs under a fixed RNG seed, so a tiny (random-init) encoder is bit-identical across
processes: the demo and the latent cache rely on that.  Entries marked ``pretrained`` load weights trained here
(``vjepa_wam.encoders.pretrained``) by default.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass

import torch

from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract
from vjepa_wam.core.registry import Registry

FAMILY_MODULES = (
    "vjepa_wam.encoders.vjepa",
    "vjepa_wam.encoders.dino",
    "vjepa_wam.encoders.wan",
    "vjepa_wam.encoders.internvideo",
    "vjepa_wam.encoders.pretrained",  # last: its entries extend the tiny entries above
)
BUILD_SEED = 0

#: builder(name, contract, weights, **options) -> FrozenEncoder (on the current default device)
Builder = Callable[..., FrozenEncoder]


@dataclass(frozen=True)
class EncoderEntry:
    """One registered encoder.

    Args:
        name: registry name (``family_arch`` style).
        family: model family shared by the real and tiny variants (``vjepa2_1``, ``dinov2``, ...).
        contract: the preprocessing contract used in every stage.
        builder: callable ``(name, contract, weights, **options) -> FrozenEncoder``.
        weight_format: the official weight layout(s) ``weights`` may point to.
        description: one line for ``vjepa-wam encoders``.
        pretrained: the default weights are trained ones shipped with the package (``vjepa_wam.encoders.pretrained``);
            False: official weights must be given, or the seeded random init is used.
        default_weights: pretrained entries: the shipped weights file, built when no ``weights`` are given.
        tiny: a tiny variant (seconds on a CPU: tests, the demo, the CPU sweeps), not a published model.
    """

    name: str
    family: str
    contract: PreprocessContract
    builder: Builder
    weight_format: str
    description: str
    pretrained: bool = False
    default_weights: str | None = None
    tiny: bool = False


def _load_families() -> None:
    for module in FAMILY_MODULES:
        importlib.import_module(module)


_REGISTRY: Registry[EncoderEntry] = Registry("encoder", load=_load_families)


def register_encoder(entry: EncoderEntry) -> EncoderEntry:
    """Add ``entry``; a name registered twice raises ValueError."""
    return _REGISTRY.register(entry.name, entry)


def list_encoders() -> list[str]:
    """All registered names, sorted."""
    return _REGISTRY.names()


def encoder_entry(name: str) -> EncoderEntry:
    """The entry registered as ``name``; an unknown name raises ValueError listing the closest names."""
    return _REGISTRY.get(name)


def tiny_encoders() -> list[str]:
    """One tiny random-init variant per registered family (``EncoderEntry.tiny``, not pretrained; the first by name)."""
    by_family: dict[str, str] = {}
    for name in list_encoders():
        entry = encoder_entry(name)
        if entry.tiny and not entry.pretrained:
            by_family.setdefault(entry.family, name)
    return sorted(by_family.values())


def build_encoder(
    name: str, weights: str | None = None, device: str | torch.device = "cpu", **overrides: object
) -> FrozenEncoder:
    """Build the frozen encoder ``name`` (eval mode, ``requires_grad=False``).

    Args:
        name: registry name.
        weights: local file/directory (or hub id, when a network exists) in the entry's ``weight_format``;
            ``None`` keeps the seeded random init (the tiny variants are meant for that).
        device: where the encoder lives; ``"meta"`` builds without memory (parameter counts).
        **overrides: ``resolution`` (int, input side in pixels: the grid follows) and family options
            documented by each builder; unknown options raise ValueError.
    """
    entry = encoder_entry(name)
    contract = entry.contract
    if "resolution" in overrides:
        contract = dataclasses.replace(contract, resolution=int(overrides.pop("resolution")))  # type: ignore[arg-type]
    device = torch.device(device)
    if device.type == "meta" and weights is not None:
        raise ValueError(f"encoder {name!r}: weights cannot be loaded on the meta device (got {weights!r})")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(BUILD_SEED)
        if device.type == "meta":
            with torch.device("meta"):
                encoder = entry.builder(name, contract, weights, **overrides)
        else:
            encoder = entry.builder(name, contract, weights, **overrides).to(device)
    return encoder.freeze()


def parameter_count(encoder: torch.nn.Module) -> int:
    """Parameters of what the encoder runs (sub-models that are never run are not kept)."""
    return sum(p.numel() for p in encoder.parameters())


def describe_encoders() -> list[dict]:
    """One dict per entry (for ``vjepa-wam encoders --json``); parameters counted on the meta device."""
    rows = []
    for name in list_encoders():
        entry = encoder_entry(name)
        c = entry.contract
        rows.append(
            {
                "name": name,
                "family": entry.family,
                "params": parameter_count(build_encoder(name, device="meta")),
                "dim": c.dim,
                "grid": list(c.grid),
                "frames_per_tubelet": list(c.frames_per_tubelet),
                "resolution": c.resolution,
                "weight_format": entry.weight_format,
                "description": entry.description,
                "pretrained": entry.pretrained,
                "tiny": entry.tiny,
            }
        )
    return rows


def unknown_options(name: str, options: dict) -> None:
    """Builders call this with what is left of their options: any left is a user error."""
    if options:
        raise ValueError(f"encoder {name!r}: unknown option(s) {sorted(options)}")


def weights_identity(name: str, weights: str | None) -> str | None:
    """The sha256 of the weights ``build_encoder(name, weights=weights)`` loads: ``weights``, else the entry's shipped
    default; None for the seeded random init.  What checkpoints, latent caches and the policy server compare."""
    from vjepa_wam.encoders.checkpoints import weights_digest

    return weights_digest(weights if weights is not None else encoder_entry(name).default_weights)
