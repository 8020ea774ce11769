"""V-JEPA pretraining: masked latent prediction against an EMA target encoder.

The context encoder (the student) sees the visible tokens of a clip; a narrow predictor, given mask tokens at the
hidden positions (3D RoPE at their coordinates), predicts what the target encoder (an EMA of the student, no
gradients) computes for those positions from the whole clip; the loss is L1 (V-JEPA).  Masks are tubes: a spatial
mask of a few random blocks, the same in every tubelet, so the model cannot copy a token from its neighbour in
time; every step alternates a short-range mask (``blocks[0]`` blocks covering ``mask_ratios[0]``) and a long-range
one (``blocks[1]``, ``mask_ratios[1]``).  One mask serves a whole batch (the RoPE tables are per sequence).

What differs between the two variants follows their architectures (``vjepa_wam.encoders.vjepa.VJEPAArch``):

* V-JEPA 2 (one output norm): the target is the layer-normed output of the target encoder's last block, the loss
  is on the hidden tokens only.
* V-JEPA 2.1 (four ``norms_block``, image tokenizer and modality embeddings): hierarchical targets, the
  concatenation of four levels (blocks ``round(depth * k / 4) - 1``, k = 1..4, each through its own
  ``norms_block`` and a layer norm, as the released model's four outputs); a dense loss that also predicts the
  visible tokens (weight ``dense_weight``); and a share ``image_fraction`` of steps on single frames through
  ``patch_embed_img`` + ``img_mod_embed`` (joint image-video training).

The exported encoder is the EMA target, as V-JEPA releases it.  Shape letters as in ``vjepa_wam/core/constants.py``;
P tubelets, M encoder width.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.encoders.base import FrozenEncoder
from experiments.pretraining.base import PretrainObjective, ema_copy, ema_update, momentum_at, trainable_encoder
from vjepa_wam.encoders.vjepa import Block, VJEPAArch, VJEPAEncoder, VJEPAViT
from vjepa_wam.nn.rope import grid_coords


def hierarchy_layers(depth: int, levels: int = 4) -> list[int]:
    """Block indices of the hierarchical outputs (24 blocks: 5, 11, 17, 23; 2 blocks: 0, 0, 1, 1)."""
    return [max(0, round(depth * (k + 1) / levels) - 1) for k in range(levels)]


def tube_mask(
    tubelets: int, grid: tuple[int, int], ratio: float, blocks: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """(visible, hidden) token indices of a tube mask over ``tubelets`` x grid tokens ordered (tubelet, row, col).

    ``blocks`` random rectangles (aspect 0.75-1.5) of together about ``ratio`` of the grid come first, then random
    positions, until exactly ``round(ratio * h * w)`` spatial positions (at least one kept) are hidden.
    """
    h, w = grid
    hidden = min(max(1, round(ratio * h * w)), h * w - 1)
    uniform = lambda: float(torch.rand((), generator=generator))  # noqa: E731
    score = torch.zeros(h, w)
    for _ in range(blocks):
        area, aspect = (
            ratio / blocks * h * w * (0.8 + 0.4 * uniform()),
            math.exp(math.log(0.75) + math.log(2) * uniform()),
        )
        bh = min(h, max(1, round(math.sqrt(area * aspect))))
        bw = min(w, max(1, round(math.sqrt(area / aspect))))
        top, left = int(uniform() * (h - bh + 1)), int(uniform() * (w - bw + 1))
        score[top : top + bh, left : left + bw] = 1.0
    score += 0.5 * torch.rand(h, w, generator=generator)
    spatial = torch.zeros(h * w, dtype=torch.bool)
    spatial[score.flatten().topk(hidden).indices] = True
    tube = spatial.repeat(tubelets)
    return (~tube).nonzero().squeeze(1), tube.nonzero().squeeze(1)


class JEPAPredictor(nn.Module):
    """Narrow ViT with the encoder's RoPE blocks: context tokens + mask tokens -> predicted target features."""

    def __init__(self, arch: VJEPAArch, dim: int, depth: int, heads: int, target_dim: int) -> None:
        super().__init__()
        block_arch = dataclasses.replace(arch, dim=dim, depth=depth, heads=heads)
        self.embed = nn.Linear(arch.dim, dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.blocks = nn.ModuleList([Block(block_arch) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.head = nn.Linear(dim, target_dim)
        nn.init.trunc_normal_(self.mask_token, std=0.02)

    def forward(
        self, context_BNM: torch.Tensor, coords_context_N3: torch.Tensor, coords_hidden_N3: torch.Tensor
    ) -> torch.Tensor:
        """(B, Nv, M) context -> (B, Nv + Nh, target_dim): predictions at the visible, then the hidden positions."""
        b = context_BNM.shape[0]
        x = torch.cat([self.embed(context_BNM), self.mask_token.expand(b, len(coords_hidden_N3), -1)], dim=1)
        coords = torch.cat([coords_context_N3, coords_hidden_N3])
        for blk in self.blocks:
            x = blk(x, coords)
        return self.head(self.norm(x))


class JEPAObjective(PretrainObjective):
    """V-JEPA 2 / 2.1 pretraining of a :class:`~vjepa_wam.encoders.vjepa.VJEPAEncoder` (see the module docstring).

    Args:
        encoder: registry name (``vjepa2_tiny``, ``vjepa2_1_tiny``, ``vjepa2_1_tiny_p16``).
        predictor_dim: predictor width.
        predictor_depth: predictor blocks.
        predictor_heads: predictor attention heads.
        mask_ratios: hidden share of the grid of the (short-range, long-range) masks.
        blocks: rectangles of the (short-range, long-range) masks.
        ema: target momentum at the start and at the end of training (linear in between).
        hierarchical: four-level targets (None: when the architecture has four ``norms_block``, V-JEPA 2.1).
        dense_weight: weight of the loss on the visible tokens (None: 0.5 for V-JEPA 2.1, 0 for V-JEPA 2).
        image_fraction: share of single-frame steps through the image tokenizer (None: 0.25 when the
            architecture has one, V-JEPA 2.1; else 0).
        seed: seeds the masks and the choice of image steps.
    """

    def __init__(
        self,
        encoder: str = "vjepa2_1_tiny_p16",
        predictor_dim: int = 64,
        predictor_depth: int = 2,
        predictor_heads: int = 2,
        mask_ratios: tuple[float, float] = (0.6, 0.85),
        blocks: tuple[int, int] = (4, 1),
        ema: tuple[float, float] = (0.996, 1.0),
        hierarchical: bool | None = None,
        dense_weight: float | None = None,
        image_fraction: float | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(encoder)
        student = trainable_encoder(encoder)
        if not isinstance(student, VJEPAEncoder):
            raise ValueError(f"the jepa objective trains V-JEPA encoders; {encoder!r} is {type(student).__name__}")  # noqa: TRY004
        arch = student.vit.arch
        self.hierarchical = arch.output_norms == 4 if hierarchical is None else hierarchical
        self.dense_weight = (0.5 if arch.output_norms == 4 else 0.0) if dense_weight is None else dense_weight
        self.image_fraction = (0.25 if arch.image_patch_embed else 0.0) if image_fraction is None else image_fraction
        if self.image_fraction and not arch.image_patch_embed:
            raise ValueError(f"image_fraction={self.image_fraction}: {encoder!r} has no image tokenizer")
        self.levels = hierarchy_layers(arch.depth) if self.hierarchical else [arch.depth - 1]
        self.student, self.target = student, ema_copy(student)
        self.predictor = JEPAPredictor(
            arch, predictor_dim, predictor_depth, predictor_heads, arch.dim * len(self.levels)
        )
        self.mask_ratios, self.blocks, self.ema = tuple(mask_ratios), tuple(blocks), tuple(ema)
        self.generator = torch.Generator().manual_seed(seed)
        self.steps = 0

    def _embed(self, vit: VJEPAViT, pixels_BCTHW: torch.Tensor, image: bool) -> torch.Tensor:
        if image:
            return vit.patch_embed_img(pixels_BCTHW) + vit.img_mod_embed
        return vit.embed(pixels_BCTHW)

    @torch.no_grad()
    def targets(self, pixels_BCTHW: torch.Tensor, image: bool, coords_N3: torch.Tensor) -> torch.Tensor:
        """Target features of every token (B, N, M * levels), layer-normed per level."""
        vit = self.target.vit
        x, outputs = self._embed(vit, pixels_BCTHW, image), []
        for blk in vit.blocks:
            x = blk(x, coords_N3)
            outputs.append(x)
        norms = list(vit.norms_block) if self.hierarchical else [vit.output_norm()]
        feats = [F.layer_norm(norm(outputs[layer]), (x.shape[-1],)) for norm, layer in zip(norms, self.levels)]
        return torch.cat(feats, dim=-1)

    def loss(self, batch: dict[str, Any], progress: float) -> dict[str, torch.Tensor]:
        pixels = self.student.preprocess(batch["video"][:, None])  # (B, C, T, R, R)
        image = bool(self.image_fraction) and float(torch.rand((), generator=self.generator)) < self.image_fraction
        if image:
            pixels = pixels[:, :, -1:]
        arch, c = self.student.vit.arch, self.contract
        tubelets = pixels.shape[2] // (1 if image else c.tubelet_size)
        coords = grid_coords(range(tubelets), 1, c.grid, arch.canonical_grid)
        kind = self.steps % 2
        self.steps += 1
        visible, hidden = tube_mask(tubelets, c.grid, self.mask_ratios[kind], self.blocks[kind], self.generator)
        tokens = self._embed(self.student.vit, pixels, image)
        context = self.student.vit.forward_tokens(tokens[:, visible], coords[visible])
        predicted = self.predictor(context, coords[visible], coords[hidden])
        target = self.targets(pixels, image, coords)
        losses = {"loss_hidden": (predicted[:, len(visible) :] - target[:, hidden]).abs().mean()}
        losses["loss"] = losses["loss_hidden"]
        if self.dense_weight:
            losses["loss_visible"] = (predicted[:, : len(visible)] - target[:, visible]).abs().mean()
            losses["loss"] = losses["loss"] + self.dense_weight * losses["loss_visible"]
        return losses

    def after_step(self, progress: float) -> None:
        ema_update(self.target, self.student, momentum_at(self.ema, progress))

    def export(self) -> FrozenEncoder:
        return copy.deepcopy(self.target).freeze()
