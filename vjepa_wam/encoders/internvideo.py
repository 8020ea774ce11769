"""InternVideo3 and InternVideo2 vision towers as frozen encoders (video-understanding foundations).

InternVideo3 (Table 4, 1152-d, ~416M): the Qwen3-VL-style tower of OpenGVLab/InternVideo
``InternVideo3/InternVideo3_sft/xtuner/v1/model/compose/internvideo3/modeling_vision.py``, written here
with its parameter names: ``patch_embed.proj`` (Conv3d over 2 frames x 16 x 16), ``pos_embed`` (an
``nn.Embedding`` over a 48x48 grid, bilinearly resampled to the input grid), ``blocks.i.{norm1, attn.qkv,
attn.proj, norm2, mlp.linear_fc1, mlp.linear_fc2}`` (tanh-GELU MLP) and 2D rotary embeddings on
(row, column) in the rotate-half pairing.  No final norm: the output is the last block's hidden states.
Attention is restricted to each temporal patch (the tower's ``cu_seqlens``), so every 2-frame tubelet
is encoded independently.  Pixels in [-1, 1] (mean = std = 0.5, the Qwen3-VL processor).  Released
weights: the full model's safetensors (sharded directory or a single file), keys ``model.visual.*``;
``model.visual.merger.*`` / ``deepstack_merger_list.*`` (the projector) and every other sub-model are not
run.  What is run: the tower (415.8M at the default config).

InternVideo2 (``internvideo2_1b``): the single-modality ``InternVideo2`` ViT-1B/14 of
``InternVideo2/single_modality/models/internvideo2.py`` (tubelet 1, CLS token, learned joint 3D
``pos_embed`` for 8 frames of a 16x16 grid, RMSNorm, q/k RMSNorm, layer scale, no qkv bias, tanh-GELU
MLP), run on the later frame of each tubelet at 196 px (14x14 grid): the spatial position grid is
resampled, the first P temporal positions used.  Output: hidden states of the last block, CLS dropped.  The
attention-pool / classifier head (``clip_projector``, ``fc_norm``, ``head``) is not run.  ImageNet normalization.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.encoders import checkpoints as ckpt
from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract, TubeletEncoder
from vjepa_wam.encoders.registry import Builder, EncoderEntry, register_encoder, unknown_options
from vjepa_wam.encoders.vjepa import IMAGENET_MEAN, IMAGENET_STD, MLP, PatchEmbed3D
from vjepa_wam.nn.attention import merge_heads, split_heads


# -- InternVideo3 ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IV3Arch:
    """InternVideo3 vision tower size (defaults: the released config)."""

    dim: int = 1152
    depth: int = 27
    heads: int = 16
    mlp_hidden: int = 4304
    patch_size: int = 16
    temporal_patch: int = 2
    pos_grid: int = 48  # sqrt(num_position_embeddings = 2304)


IV3_PREFIX = "model.visual."
IV3_NOT_RUN = ("merger.", "deepstack_merger_list.")


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def iv3_rotary(grid: tuple[int, int], head_dim: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin (N, head_dim) for raster tokens: [row freqs, col freqs] twice, head_dim/4 frequencies each."""
    rot = head_dim // 2
    inv_freq = 1.0 / 10000 ** (torch.arange(0, rot, 2, device=device, dtype=torch.float32) / rot)
    rows, cols = torch.meshgrid(
        torch.arange(grid[0], device=device), torch.arange(grid[1], device=device), indexing="ij"
    )
    freqs = torch.cat([rows.flatten()[:, None] * inv_freq, cols.flatten()[:, None] * inv_freq], dim=-1)
    emb = torch.cat([freqs, freqs], dim=-1)
    return emb.cos(), emb.sin()


class IV3Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x_BNM: torch.Tensor, cos_sin: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        cos, sin = cos_sin
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(x_BNM).chunk(3, dim=-1))
        q = (q.float() * cos + rotate_half(q.float()) * sin).to(v.dtype)
        k = (k.float() * cos + rotate_half(k.float()) * sin).to(v.dtype)
        return self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))


class IV3MLP(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.linear_fc1, self.linear_fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear_fc2(F.gelu(self.linear_fc1(x), approximate="tanh"))


class IV3Block(nn.Module):
    def __init__(self, arch: IV3Arch) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(arch.dim, eps=1e-6), nn.LayerNorm(arch.dim, eps=1e-6)
        self.attn, self.mlp = IV3Attention(arch.dim, arch.heads), IV3MLP(arch.dim, arch.mlp_hidden)

    def forward(self, x: torch.Tensor, cos_sin: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), cos_sin)
        return x + self.mlp(self.norm2(x))


class InternVideo3Vision(nn.Module):
    """The InternVideo3 vision tower with the official parameter names."""

    def __init__(self, arch: IV3Arch) -> None:
        super().__init__()
        self.arch = arch
        self.patch_embed = PatchEmbed3D(arch.dim, arch.patch_size, arch.temporal_patch)
        self.pos_embed = nn.Embedding(arch.pos_grid**2, arch.dim)
        self.blocks = nn.ModuleList([IV3Block(arch) for _ in range(arch.depth)])
        for m in self.modules():  # the tower's from-scratch init: normal(0.02) weights, zero biases
            if isinstance(m, (nn.Linear, nn.Conv3d, nn.Embedding)):
                nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, (nn.Linear, nn.Conv3d)):
                nn.init.zeros_(m.bias)

    def position_embedding(self, grid: tuple[int, int]) -> torch.Tensor:
        """Bilinear resample (corner-aligned, as the tower's ``fast_pos_embed_interpolate``): (h*w, M)."""
        g = self.arch.pos_grid
        table = self.pos_embed.weight.reshape(1, g, g, -1).permute(0, 3, 1, 2)
        table = F.interpolate(table.float(), size=grid, mode="bilinear", align_corners=True)
        return table[0].flatten(1).transpose(0, 1).to(self.pos_embed.weight.dtype)

    def forward(self, pixels_NCFHW: torch.Tensor) -> torch.Tensor:
        grid = (pixels_NCFHW.shape[-2] // self.arch.patch_size, pixels_NCFHW.shape[-1] // self.arch.patch_size)
        x = self.patch_embed(pixels_NCFHW) + self.position_embedding(grid)
        cos_sin = iv3_rotary(grid, self.arch.dim // self.arch.heads, x.device)
        for blk in self.blocks:
            x = blk(x, cos_sin)
        return x


class InternVideo3Encoder(TubeletEncoder):
    """InternVideo3 tower on every 2-frame tubelet independently (attention within a temporal patch)."""

    def __init__(self, name: str, contract: PreprocessContract, arch: IV3Arch, weights: str | None = None) -> None:
        super().__init__(name, contract, weights)
        self.tower = InternVideo3Vision(arch)

    def encode_tubelets(self, pixels_NCFHW: torch.Tensor) -> torch.Tensor:
        return self.tower(pixels_NCFHW)

    def load_official(self, path: Path) -> None:
        """Strict load of the ``model.visual.*`` tower keys (projector and language model not run)."""
        state = ckpt.strip_prefix(ckpt.read_safetensors(path, prefix=IV3_PREFIX), IV3_PREFIX)
        ckpt.load_strict(self.tower, ckpt.drop_prefixes(state, IV3_NOT_RUN), path)


# -- InternVideo2 ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IV2Arch:
    """InternVideo2 single-modality ViT size (defaults: InternVideo2-1B/14, 8 frames, 224 px)."""

    dim: int = 1408
    depth: int = 40
    heads: int = 16
    mlp_ratio: float = 48 / 11
    patch_size: int = 14
    pos_frames: int = 8
    pos_grid: int = 16


IV2_NOT_RUN = ("clip_projector.", "fc_norm.", "head.")
IV2_CONTAINER_KEYS = ("model", "module", "state_dict")


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight, self.eps = nn.Parameter(torch.ones(dim)), eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        return self.weight * (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)).to(x.dtype)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(init * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class IV2Attention(nn.Module):
    """qkv without bias; q and k RMS-normalized over the full width before splitting heads."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.q_norm, self.k_norm = RMSNorm(dim), RMSNorm(dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x_BNM: torch.Tensor) -> torch.Tensor:
        q, k, v = self.qkv(x_BNM).chunk(3, dim=-1)
        q, k, v = (split_heads(t, self.heads) for t in (self.q_norm(q), self.k_norm(k), v))
        return self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))


class IV2Block(nn.Module):
    def __init__(self, arch: IV2Arch) -> None:
        super().__init__()
        self.norm1, self.attn, self.ls1 = RMSNorm(arch.dim), IV2Attention(arch.dim, arch.heads), LayerScale(arch.dim)
        self.norm2, self.ls2 = RMSNorm(arch.dim), LayerScale(arch.dim)
        # the released weights were trained with flash-attn's FusedMLP, whose activation is tanh-GELU
        self.mlp = MLP(arch.dim, int(arch.dim * arch.mlp_ratio), approximate="tanh")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class InternVideo2ViT(nn.Module):
    """The InternVideo2 ViT trunk with the official names (``patch_embed.proj``, ``cls_token``, ...)."""

    def __init__(self, arch: IV2Arch) -> None:
        super().__init__()
        self.arch = arch
        self.patch_embed = PatchEmbed3D(arch.dim, arch.patch_size, 1)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, arch.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + arch.pos_frames * arch.pos_grid**2, arch.dim))
        self.blocks = nn.ModuleList([IV2Block(arch) for _ in range(arch.depth)])
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Conv3d)):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)

    def patch_positions(self, frames: int, grid: tuple[int, int]) -> torch.Tensor:
        """Learned positions of the first ``frames`` time steps, spatially resampled: (frames*h*w, M)."""
        a = self.arch
        if frames > a.pos_frames:
            raise ValueError(f"InternVideo2 has positions for {a.pos_frames} frames; the clip feeds {frames}")
        table = self.pos_embed[0, 1:].reshape(a.pos_frames, a.pos_grid, a.pos_grid, -1)[:frames].permute(0, 3, 1, 2)
        if tuple(grid) != (a.pos_grid, a.pos_grid):
            table = F.interpolate(table.float(), size=grid, mode="bicubic", align_corners=False).to(table.dtype)
        return table.permute(0, 2, 3, 1).reshape(-1, table.shape[1])


class InternVideo2Encoder(FrozenEncoder):
    """InternVideo2: patch + position embedding in :meth:`embed`, CLS + blocks in :meth:`blocks_forward`."""

    def __init__(self, name: str, contract: PreprocessContract, arch: IV2Arch, weights: str | None = None) -> None:
        super().__init__(name, contract, weights)
        self.vit = InternVideo2ViT(arch)

    def embed(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        tokens = self.vit.patch_embed(pixels_BCTHW)
        return tokens + self.vit.patch_positions(pixels_BCTHW.shape[2], self.contract.grid)

    def blocks_forward(self, tokens_BNM: torch.Tensor, tubelets: range) -> torch.Tensor:
        cls = (self.vit.cls_token + self.vit.pos_embed[:, :1]).expand(tokens_BNM.shape[0], -1, -1)
        x = torch.cat([cls, tokens_BNM], dim=1)
        for blk in self.vit.blocks:
            x = blk(x)
        return x[:, 1:]

    def load_official(self, path: Path) -> None:
        """Strict load of a single-modality ``.pth`` (state dict, or under ``model``/``module``)."""
        raw = ckpt.read_state_file(path)
        key = next((k for k in IV2_CONTAINER_KEYS if k in raw and isinstance(raw[k], dict)), None)
        state = ckpt.select(raw, key, path) if key else raw
        ckpt.load_strict(self.vit, ckpt.drop_prefixes(ckpt.strip_prefix(state, "module."), IV2_NOT_RUN), path)


def _builder(cls: type, arch: object) -> Builder:
    def build(name: str, contract: PreprocessContract, weights: str | None, **options: object) -> FrozenEncoder:
        unknown_options(name, options)
        encoder = cls(name, contract, arch, weights)
        if weights is not None:
            encoder.load_official(ckpt.resolve_weights(weights))
        return encoder

    return build


_HALF = (0.5, 0.5, 0.5)
IV3_TINY = IV3Arch(dim=48, depth=2, heads=2, mlp_hidden=96, patch_size=8, pos_grid=6)
IV2_TINY = IV2Arch(dim=48, depth=2, heads=2, mlp_ratio=2.0, patch_size=8, pos_frames=8, pos_grid=6)
IV3_FMT = "InternVideo3 safetensors (sharded dir or file), tower keys model.visual.* ({src})"
IV2_FMT = "InternVideo2 single-modality .pth/.safetensors state dict (optionally under 'model'/'module') ({src})"
_ENTRIES = (
    ("internvideo3_vit", "internvideo3", InternVideo3Encoder, IV3Arch(),
     PreprocessContract(224, _HALF, _HALF, 16, 2, (0, 1), 1152),
     IV3_FMT.format(src="OpenGVLab InternVideo3 release"), "InternVideo3 vision tower (1152-d), per 2-frame tubelet"),
    ("internvideo3_tiny", "internvideo3", InternVideo3Encoder, IV3_TINY,
     PreprocessContract(64, _HALF, _HALF, 8, 2, (0, 1), 48),
     IV3_FMT.format(src="tests"), "tiny random InternVideo3-style tower (tests)"),
    ("internvideo2_1b", "internvideo2", InternVideo2Encoder, IV2Arch(),
     PreprocessContract(196, IMAGENET_MEAN, IMAGENET_STD, 14, 2, (1,), 1408),
     IV2_FMT.format(src="OpenGVLab InternVideo2-1B/14"), "InternVideo2 ViT-1B/14 at 196 px, later frame per tubelet"),
    ("internvideo2_tiny", "internvideo2", InternVideo2Encoder, IV2_TINY,
     PreprocessContract(64, IMAGENET_MEAN, IMAGENET_STD, 8, 2, (1,), 48),
     IV2_FMT.format(src="tests"), "tiny random InternVideo2-style ViT (tests)"),
)  # fmt: skip

for _name, _family, _cls, _arch, _contract, _fmt, _desc in _ENTRIES:
    register_encoder(EncoderEntry(_name, _family, _contract, _builder(_cls, _arch), _fmt, _desc,
                                  tiny=_arch in (IV3_TINY, IV2_TINY)))
