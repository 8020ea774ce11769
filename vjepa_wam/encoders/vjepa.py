"""V-JEPA 2 and V-JEPA 2.1 frozen video encoders (the paper's default foundation is V-JEPA 2.1 ViT-L).

V-JEPA 2.1 is not in transformers, so its ViT is written here from the public description
(facebookresearch/vjepa2 ``app/vjepa_2_1``) with the official module names, so that the released ``.pt``
loads strictly: ``patch_embed.proj`` (Conv3d, tubelet 2), ``patch_embed_img.proj`` (the image tokenizer,
tubelet 1, kept for the checkpoint but not run on video), ``img_mod_embed``/``video_mod_embed`` (the
modality embedding added after patch embedding), ``blocks.i.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1,
mlp.fc2}`` and four ``norms_block`` of which the last is the output norm.  Attention uses 3D RoPE with the
interleaved pairing and rows/columns rescaled to the 16-grid of pretraining.

V-JEPA 2 shares the layout with a single final ``norm``, the older RoPE pairing and raw row/column
positions.  Its ``.pt`` (``target_encoder``) loads into the same module; its Hugging Face format
(``facebook/vjepa2-*``: config + safetensors) runs through transformers' ``VJEPA2Encoder``, calling the
embeddings and the layers separately so the context path sees the kept tokens only (the built-in context
mask of ``VJEPA2Model`` is applied after the encoder, which is not the paper's semantics).

Shape letters as in ``vjepa_wam/core/constants.py``; M = encoder width.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.encoders import checkpoints as ckpt
from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract
from vjepa_wam.encoders.registry import Builder, EncoderEntry, register_encoder, unknown_options
from vjepa_wam.nn.attention import merge_heads, split_heads
from vjepa_wam.nn.rope import apply_rope_3d, grid_coords

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class VJEPAArch:
    """Architecture of a V-JEPA encoder.

    Args:
        dim: width M.
        depth: transformer blocks.
        heads: attention heads (head dim M / heads).
        mlp_ratio: MLP hidden width / M (hidden = int(M * ratio), e.g. 6144 for ViT-g).
        patch_size: spatial patch.
        pairing: RoPE channel pairing, "interleaved" (2.1) or "vjepa2".
        canonical_grid: rows/columns rescaled to this grid (16 for 2.1), ``None`` for raw indices (2).
        modality_embedding: add ``video_mod_embed`` after patch embedding (2.1).
        image_patch_embed: the checkpoint carries the image tokenizer ``patch_embed_img`` (2.1).
        output_norms: 4 -> ``norms_block`` (2.1, the last is applied); 1 -> ``norm`` (2).
        checkpoint_key: entry of the official ``.pt`` holding the encoder.
        ignored_keys: keys of the official file that the RoPE model has no use for (V-JEPA 2 ships an
            unused ``pos_embed``); dropped when present, never required.
    """

    dim: int
    depth: int
    heads: int
    mlp_ratio: float
    patch_size: int
    pairing: str
    canonical_grid: int | None
    modality_embedding: bool
    image_patch_embed: bool
    output_norms: int
    checkpoint_key: str
    ignored_keys: tuple[str, ...] = ()
    tubelet_size: int = 2


CHECKPOINT_PREFIX = "module.backbone."


class PatchEmbed3D(nn.Module):
    """Conv3d tokenizer: (B, C, T, H, W) -> (B, (T/t) * (H/p) * (W/p), M), order (tubelet, row, column)."""

    def __init__(self, dim: int, patch_size: int, tubelet_size: int, in_chans: int = 3) -> None:
        super().__init__()
        kernel = (tubelet_size, patch_size, patch_size)
        self.proj = nn.Conv3d(in_chans, dim, kernel_size=kernel, stride=kernel)

    def forward(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        return self.proj(pixels_BCTHW).flatten(2).transpose(1, 2)


class RoPEAttention(nn.Module):
    """Self-attention with 3D RoPE on queries and keys (``vjepa_wam.nn.rope``)."""

    def __init__(self, dim: int, heads: int, pairing: str) -> None:
        super().__init__()
        self.heads, self.pairing = heads, pairing
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x_BNM: torch.Tensor, coords_N3: torch.Tensor) -> torch.Tensor:
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(x_BNM).chunk(3, dim=-1))
        q = apply_rope_3d(q, coords_N3, self.pairing)
        k = apply_rope_3d(k, coords_N3, self.pairing)
        return self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))


class MLP(nn.Module):
    """fc1 -> GELU (exact, or "tanh" approximation) -> fc2."""

    def __init__(self, dim: int, hidden: int, approximate: str = "none") -> None:
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(approximate), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm block: x + attn(LN(x)); x + mlp(LN(x)); LayerNorm eps 1e-6."""

    def __init__(self, arch: VJEPAArch) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(arch.dim, eps=1e-6)
        self.attn = RoPEAttention(arch.dim, arch.heads, arch.pairing)
        self.norm2 = nn.LayerNorm(arch.dim, eps=1e-6)
        self.mlp = MLP(arch.dim, int(arch.dim * arch.mlp_ratio))

    def forward(self, x_BNM: torch.Tensor, coords_N3: torch.Tensor) -> torch.Tensor:
        x_BNM = x_BNM + self.attn(self.norm1(x_BNM), coords_N3)
        return x_BNM + self.mlp(self.norm2(x_BNM))


class VJEPAViT(nn.Module):
    """The V-JEPA encoder ViT with the official parameter names (see the module docstring)."""

    def __init__(self, arch: VJEPAArch) -> None:
        super().__init__()
        self.arch = arch
        self.patch_embed = PatchEmbed3D(arch.dim, arch.patch_size, arch.tubelet_size)
        if arch.image_patch_embed:
            self.patch_embed_img = PatchEmbed3D(arch.dim, arch.patch_size, 1)
        if arch.modality_embedding:
            self.img_mod_embed = nn.Parameter(torch.zeros(1, 1, arch.dim))
            self.video_mod_embed = nn.Parameter(torch.zeros(1, 1, arch.dim))
        self.blocks = nn.ModuleList([Block(arch) for _ in range(arch.depth)])
        if arch.output_norms == 1:
            self.norm = nn.LayerNorm(arch.dim, eps=1e-6)
        else:
            self.norms_block = nn.ModuleList([nn.LayerNorm(arch.dim, eps=1e-6) for _ in range(arch.output_norms)])
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Conv3d)):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        for layer_id, blk in enumerate(self.blocks, start=1):  # residual-branch rescaling of the original init
            blk.attn.proj.weight.data.div_((2.0 * layer_id) ** 0.5)
            blk.mlp.fc2.weight.data.div_((2.0 * layer_id) ** 0.5)
        if self.arch.modality_embedding:
            nn.init.normal_(self.img_mod_embed, std=1e-6)
            nn.init.normal_(self.video_mod_embed, std=1e-6)

    def embed(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        tokens = self.patch_embed(pixels_BCTHW)
        return tokens + self.video_mod_embed if self.arch.modality_embedding else tokens

    def output_norm(self) -> nn.LayerNorm:
        return self.norm if self.arch.output_norms == 1 else self.norms_block[-1]

    def forward_tokens(self, tokens_BNM: torch.Tensor, coords_N3: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            tokens_BNM = blk(tokens_BNM, coords_N3)
        return self.output_norm()(tokens_BNM)


class VJEPAEncoder(FrozenEncoder):
    """V-JEPA 2 / 2.1 frozen encoder on :class:`VJEPAViT` (native ``.pt`` format)."""

    def __init__(self, name: str, contract: PreprocessContract, arch: VJEPAArch, weights: str | None = None) -> None:
        super().__init__(name, contract, weights)
        self.vit = VJEPAViT(arch)
        # (row, column) of one tubelet's tokens in the RoPE frame, integer (a dtype cast leaves it exact): the
        # coordinates are built on the encoder's device, with no host copy per call (a CUDA graph can capture it)
        grid_hw2 = grid_coords(range(1), 1, contract.grid, None)[:, 1:].long()
        self.register_buffer("grid_hw2", grid_hw2, persistent=False)

    def embed(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        return self.vit.embed(pixels_BCTHW)

    def token_coords(self, tubelets: range) -> torch.Tensor:
        """(tubelet, row, column) RoPE coordinates (P*h*w, 3) fp32 of ``tubelets``: ``rope.grid_coords`` on device."""
        (h, w), canonical = self.contract.grid, self.vit.arch.canonical_grid
        rows, cols = self.grid_hw2.float().unbind(-1)
        if canonical is not None:  # the same fp32 products as grid_coords
            rows, cols = rows * ((canonical - 1) / max(h - 1, 1)), cols * ((canonical - 1) / max(w - 1, 1))
        t = torch.arange(tubelets.start, tubelets.stop, device=rows.device, dtype=torch.float32)
        t = t.repeat_interleave(h * w)
        return torch.stack([t, rows.repeat(len(tubelets)), cols.repeat(len(tubelets))], dim=-1)

    def blocks_forward(self, tokens_BNM: torch.Tensor, tubelets: range) -> torch.Tensor:
        return self.vit.forward_tokens(tokens_BNM, self.token_coords(tubelets))

    def load_official(self, path: Path) -> None:
        """Strict load of an official ``.pt``: ``checkpoint[arch.checkpoint_key]``, prefix ``module.backbone.``."""
        arch = self.vit.arch
        state = ckpt.strip_prefix(ckpt.select(ckpt.read_torch(path), arch.checkpoint_key, path), CHECKPOINT_PREFIX)
        state = {k: v for k, v in state.items() if k not in arch.ignored_keys}
        ckpt.load_strict(self.vit, state, path)


def official_state_dict(encoder: VJEPAEncoder) -> dict:
    """The encoder's weights in the official ``.pt`` layout (used to write test checkpoints)."""
    state = {CHECKPOINT_PREFIX + k: v.clone() for k, v in encoder.vit.state_dict().items()}
    return {encoder.vit.arch.checkpoint_key: state}


class VJEPA2HFEncoder(FrozenEncoder):
    """V-JEPA 2 in the Hugging Face format, running transformers' ``VJEPA2Encoder`` (``VJEPA2Model.encoder``).

    The model must be built with ``config.crop_size`` = the contract resolution: transformers decomposes
    token ids into (tubelet, row, column) with the grid of ``crop_size``, whereas the original encoder
    uses the actual input grid; with a matching crop size both agree at any resolution.
    """

    def __init__(self, name: str, contract: PreprocessContract, hf: nn.Module, weights: str | None = None) -> None:
        super().__init__(name, contract, weights)
        if hf.config.crop_size != contract.resolution:
            raise ValueError(
                f"{name}: VJEPA2 config crop_size {hf.config.crop_size} != resolution {contract.resolution}"
            )
        self.hf = hf

    def embed(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        return self.hf.embeddings(pixels_BCTHW.transpose(1, 2))  # transformers takes (B, T, C, H, W)

    def blocks_forward(self, tokens_BNM: torch.Tensor, tubelets: range) -> torch.Tensor:
        assert tubelets.start == 0, "token ids are positions from the first tubelet"
        for layer in self.hf.layer:  # position ids default to arange(N): the kept tokens are the first N
            tokens_BNM = layer(tokens_BNM, None)[0]
        return self.hf.layernorm(tokens_BNM)


def load_hf_vjepa2(name: str, contract: PreprocessContract, path: Path) -> nn.Module:
    """``VJEPA2Model`` from a Hugging Face directory, strictly; returns its encoder (the predictor is not run)."""
    from transformers import VJEPA2Model

    model = ckpt.load_hf_pretrained(VJEPA2Model, path, crop_size=contract.resolution)
    found = (model.config.hidden_size, model.config.patch_size, model.config.tubelet_size)
    wanted = (contract.dim, contract.patch_size, contract.tubelet_size)
    if found != wanted:
        raise ValueError(
            f"{path}/config.json: (hidden_size, patch_size, tubelet_size) = {found}, but encoder {name!r} "
            f"expects {wanted}"
        )
    return model.encoder


def _builder(arch: VJEPAArch, hf_format: bool) -> Builder:
    def build(name: str, contract: PreprocessContract, weights: str | None, **options: object) -> FrozenEncoder:
        unknown_options(name, options)
        path = ckpt.resolve_weights(weights) if weights is not None else None
        if hf_format and path is not None and path.is_dir():
            return VJEPA2HFEncoder(name, contract, load_hf_vjepa2(name, contract, path), weights)
        encoder = VJEPAEncoder(name, contract, arch, weights)
        if path is not None:
            encoder.load_official(path)
        return encoder

    return build


def _contract(resolution: int, patch: int, dim: int) -> PreprocessContract:
    return PreprocessContract(resolution, IMAGENET_MEAN, IMAGENET_STD, patch, 2, (0, 1), dim)


def _arch_21(dim: int, depth: int, heads: int, mlp_ratio: float, patch: int, key: str) -> VJEPAArch:
    return VJEPAArch(dim, depth, heads, mlp_ratio, patch, "interleaved", 16, True, True, 4, key)


def _arch_2(dim: int, depth: int, heads: int, mlp_ratio: float, patch: int) -> VJEPAArch:
    return VJEPAArch(
        dim, depth, heads, mlp_ratio, patch, "vjepa2", None, False, False, 1, "target_encoder", ("pos_embed",)
    )


FMT_21 = "V-JEPA 2.1 .pt: checkpoint['{key}'], keys prefixed module.backbone. ({file})"
FMT_2 = (
    "V-JEPA 2 .pt: checkpoint['target_encoder'], keys prefixed module.backbone. ({file}); or a Hugging Face "
    "directory / hub id {hub} (config.json + model.safetensors)"
)
_ENTRIES = (
    ("vjepa2_1_vitl16", "vjepa2_1", _arch_21(1024, 24, 16, 4.0, 16, "ema_encoder"), 224, False,
     FMT_21.format(key="ema_encoder", file="vjepa2_1_vitl_dist_vitG_384.pt"), "V-JEPA 2.1 ViT-L/16 (paper default)"),
    ("vjepa2_1_vitg16", "vjepa2_1", _arch_21(1408, 40, 22, 48 / 11, 16, "target_encoder"), 224, False,
     FMT_21.format(key="target_encoder", file="vjepa2_1_vitg_384.pt"), "V-JEPA 2.1 ViT-g/16"),
    ("vjepa2_1_tiny", "vjepa2_1", _arch_21(64, 2, 2, 4.0, 8, "ema_encoder"), 64, False,
     FMT_21.format(key="ema_encoder", file="tests"), "tiny random V-JEPA 2.1 (tests, CPU demo)"),
    ("vjepa2_1_tiny_p16", "vjepa2_1", _arch_21(64, 2, 2, 4.0, 16, "ema_encoder"), 64, False,
     FMT_21.format(key="ema_encoder", file="tests"), "tiny random V-JEPA 2.1 with 16 px patches (4 x 4 tokens)"),
    ("vjepa2_vitl16", "vjepa2", _arch_2(1024, 24, 16, 4.0, 16), 224, True,
     FMT_2.format(file="vitl.pt", hub="facebook/vjepa2-vitl-fpc64-256"), "V-JEPA 2 ViT-L/16"),
    ("vjepa2_vitg16", "vjepa2", _arch_2(1408, 40, 22, 48 / 11, 16), 224, True,
     FMT_2.format(file="vitg.pt", hub="facebook/vjepa2-vitg-fpc64-256"), "V-JEPA 2 ViT-g/16"),
    ("vjepa2_tiny", "vjepa2", _arch_2(64, 2, 2, 4.0, 8), 64, True,
     FMT_2.format(file="tests", hub="(tests)"), "tiny random V-JEPA 2 (tests)"),
)  # fmt: skip

_TINY = {"vjepa2_1_tiny", "vjepa2_1_tiny_p16", "vjepa2_tiny"}  # the tiny variants (EncoderEntry.tiny)
for _name, _family, _arch, _res, _hf, _fmt, _desc in _ENTRIES:
    register_encoder(
        EncoderEntry(_name, _family, _contract(_res, _arch.patch_size, _arch.dim), _builder(_arch, _hf), _fmt, _desc,
                     tiny=_name in _TINY)
    )
