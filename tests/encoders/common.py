"""Tiny clips and helpers shared by the encoder tests."""

from __future__ import annotations

import torch

TINY = (
    "vjepa2_1_tiny",
    "vjepa2_tiny",
    "dinov2_tiny",
    "dinov3_tiny",
    "wan2_2_vae_tiny",
    "internvideo2_tiny",
    "internvideo3_tiny",
)
FRAMES = 10  # 5 tubelets: 1 context + 4 future (docs/reference.md "Token geometry")


def tiny_clip(batch: int = 2, views: int = 2, frames: int = FRAMES, side: int = 48, seed: int = 0) -> torch.Tensor:
    """uint8 (B, V, T, C, H, W) with smooth structure (random blobs), so encoders see real variation."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch * views * frames, 3, 6, 6, generator=g)
    video = torch.nn.functional.interpolate(coarse, size=(side, side), mode="bilinear", align_corners=False)
    video = (video * 255).round().clamp(0, 255).to(torch.uint8)
    return video.reshape(batch, views, frames, 3, side, side)


@torch.no_grad()
def randomize(module: torch.nn.Module, seed: int = 1, scale: float = 0.05) -> torch.nn.Module:
    """Perturb every parameter (so a loaded checkpoint is distinguishable from the seeded init)."""
    g = torch.Generator().manual_seed(seed)
    for p in module.parameters():
        p.add_(torch.randn(p.shape, generator=g) * scale)
    return module
