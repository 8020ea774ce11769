"""DINOv2 ViT-L/14 and DINOv3 ViT-L/16 frozen image encoders (discriminative foundations of Table 4).

Image encoders see one frame per tubelet, the later of each pair (``frames_per_tubelet=(1,)``), with
ImageNet normalization; CLS and register tokens are dropped.  Alignment (paper appendix "Input
alignment"): DINOv2 L/14 at 196 px and DINOv3 L/16 at 224 px both give the 14x14 grid of V-JEPA ViT-L.

Two official weight layouts are accepted and each runs its own library's model:
    * timm: a state-dict file (``model.safetensors``, ``pytorch_model.bin``) or a timm hub directory
      (``config.json`` with ``architecture``); model ``vit_large_patch14_dinov2`` (pos-embed of the
      518 px pretraining grid, resampled to the input) or ``vit_large_patch16_dinov3`` (RoPE, 4 registers);
    * Hugging Face transformers: a directory with ``config.json`` (``model_type`` ``dinov2`` or
      ``dinov3_vit``) and ``model.safetensors`` (``facebook/dinov2-large``,
      ``facebook/dinov3-vitl16-pretrain-lvd1689m``).
Without weights the timm model is built (seeded random init).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from vjepa_wam.encoders import checkpoints as ckpt
from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract, TubeletEncoder
from vjepa_wam.encoders.registry import Builder, EncoderEntry, register_encoder, unknown_options
from vjepa_wam.encoders.vjepa import IMAGENET_MEAN, IMAGENET_STD

TIMM_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


@dataclass(frozen=True)
class DinoArch:
    """How to build one DINO variant in each library.

    Args:
        timm_arch: timm model name.
        timm_kwargs: extra ``timm.create_model`` arguments (size overrides for tiny variants).
        hf_model_type: ``model_type`` of the transformers config this family accepts.
        hf_class: transformers model class name.
    """

    timm_arch: str
    hf_model_type: str
    hf_class: str
    timm_kwargs: dict = field(default_factory=dict)


class DinoEncoder(TubeletEncoder):
    """A DINO backbone applied to every fed frame independently; prefix tokens dropped."""

    def __init__(self, name: str, contract: PreprocessContract, backbone: nn.Module, weights: str | None) -> None:
        super().__init__(name, contract, weights)
        self.backbone = backbone

    def frame_features(self, frames_NCHW: torch.Tensor) -> torch.Tensor:
        """(N, C, R, R) -> final-normed tokens (N, prefix + h*w, D)."""
        return self.backbone.forward_features(frames_NCHW)

    def encode_tubelets(self, pixels_NCFHW: torch.Tensor) -> torch.Tensor:
        return self.frame_features(pixels_NCFHW[:, :, 0])[:, self.contract.prefix_tokens :]


class HFDinoEncoder(DinoEncoder):
    """The same encoder on a transformers ``Dinov2Model`` / ``DINOv3ViTModel``."""

    def frame_features(self, frames_NCHW: torch.Tensor) -> torch.Tensor:
        return self.backbone(pixel_values=frames_NCHW).last_hidden_state


def _timm_model(arch: DinoArch) -> nn.Module:
    import timm

    return timm.create_model(arch.timm_arch, pretrained=False, num_classes=0, dynamic_img_size=True, **arch.timm_kwargs)


def _timm_state(path: Path) -> tuple[dict, Path]:
    if path.is_dir():
        config = ckpt.read_json(path / "config.json")
        if "architecture" not in config:
            raise ValueError(f"{path}/config.json: not a timm model directory (no 'architecture' key)")
        files = [path / f for f in TIMM_WEIGHT_FILES if (path / f).is_file()]
        if not files:
            raise FileNotFoundError(f"{path}: expected one of {TIMM_WEIGHT_FILES}")
        path = files[0]
    return ckpt.read_state_file(path), path


def _hf_model(name: str, arch: DinoArch, path: Path) -> nn.Module:
    import transformers

    model_type = ckpt.read_json(path / "config.json")["model_type"]
    if model_type != arch.hf_model_type:
        raise ValueError(
            f"{path}/config.json: model_type {model_type!r}, but encoder {name!r} expects {arch.hf_model_type!r}"
        )
    return ckpt.load_hf_pretrained(getattr(transformers, arch.hf_class), path)


def _check_backbone(name: str, contract: PreprocessContract, dim: int, prefix: int, source: object) -> None:
    if (dim, prefix) != (contract.dim, contract.prefix_tokens):
        raise ValueError(
            f"{source}: model has width {dim} and {prefix} prefix tokens, but encoder {name!r} expects "
            f"{contract.dim} and {contract.prefix_tokens}"
        )


def _builder(arch: DinoArch) -> Builder:
    def build(name: str, contract: PreprocessContract, weights: str | None, **options: object) -> FrozenEncoder:
        unknown_options(name, options)
        path = ckpt.resolve_weights(weights) if weights is not None else None
        if path is not None and ckpt.is_hf_dir(path):
            backbone = _hf_model(name, arch, path)
            cfg = backbone.config
            _check_backbone(name, contract, cfg.hidden_size, 1 + getattr(cfg, "num_register_tokens", 0), path)
            return HFDinoEncoder(name, contract, backbone, weights)
        backbone = _timm_model(arch)
        _check_backbone(name, contract, backbone.num_features, backbone.num_prefix_tokens, arch.timm_arch)
        if path is not None:
            state, file = _timm_state(path)
            ckpt.load_strict(backbone, state, file)
        return DinoEncoder(name, contract, backbone, weights)

    return build


TINY = {"img_size": 64, "patch_size": 8, "embed_dim": 32, "depth": 2, "num_heads": 2}
DINOV2 = DinoArch("vit_large_patch14_dinov2", "dinov2", "Dinov2Model", {"img_size": 518})
DINOV3 = DinoArch("vit_large_patch16_dinov3", "dinov3_vit", "DINOv3ViTModel")
FMT = "timm state dict / timm hub dir ({timm}) or Hugging Face dir ({hf}: config.json + model.safetensors)"
_ENTRIES = (
    ("dinov2_vitl14", "dinov2", DINOV2, 196, 14, 1024, 1,
     FMT.format(timm="timm/vit_large_patch14_dinov2.lvd142m", hf="facebook/dinov2-large"),
     "DINOv2 ViT-L/14 at 196 px (14x14 grid)"),
    ("dinov2_tiny", "dinov2", DinoArch(DINOV2.timm_arch, "dinov2", "Dinov2Model", TINY), 64, 8, 32, 1,
     FMT.format(timm="tests", hf="tests"), "tiny random DINOv2 (tests)"),
    ("dinov3_vitl16", "dinov3", DINOV3, 224, 16, 1024, 5,
     FMT.format(timm="timm/vit_large_patch16_dinov3.lvd1689m", hf="facebook/dinov3-vitl16-pretrain-lvd1689m"),
     "DINOv3 ViT-L/16 at 224 px (14x14 grid; CLS + 4 registers dropped)"),
    ("dinov3_tiny", "dinov3", DinoArch(DINOV3.timm_arch, "dinov3_vit", "DINOv3ViTModel", TINY), 64, 8, 32, 5,
     FMT.format(timm="tests", hf="tests"), "tiny random DINOv3 (tests)"),
)  # fmt: skip

for _name, _family, _arch, _res, _patch, _dim, _prefix, _fmt, _desc in _ENTRIES:
    _contract = PreprocessContract(_res, IMAGENET_MEAN, IMAGENET_STD, _patch, 2, (1,), _dim, _prefix)
    register_encoder(
        EncoderEntry(_name, _family, _contract, _builder(_arch), _fmt, _desc, tiny=_arch.timm_kwargs == TINY)
    )
