"""Training samples from episodes (docs/reference.md "Token geometry").

For a decision step ``t`` of an episode of length T:

* the clip holds the frames at ``t + offset`` for every clip offset (default -4, 0, 4, ..., 32), indices
  clamped to [0, T-1]; the first ``context_frames`` (2) form the context tubelet(s), the rest the
  future tubelets;
* the action chunk is ``a[t + action_stride * k]`` for k < chunk, with a mask (K, A) that is False past
  the episode end (those rows repeat the last action);
* the state is taken at offset 0 (``s[t]``);
* the instruction is one of the episode's instructions (DROID has three), chosen by a hash of
  (seed, sample id) so that cached and online modes pick the same one;
* the sample id is ``f"{episode_id}/{t}"`` in both modes.

DROID pretraining subsamples 15 Hz to 5 Hz through the offsets (-3, 0, 3, ..., 24 source frames) and a
decision stride of 3.  Augmentation (online mode only, since it cannot be cached) is one random crop of
95-100% of the area plus one rotation within +/-3 degrees, shared by every frame and view of a clip.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from vjepa_wam.core import constants as K
from vjepa_wam.data.shards import Episode

if TYPE_CHECKING:
    import torch

CLIP_OFFSETS_LIBERO = (-4, 0, 4, 8, 12, 16, 20, 24, 28, 32)  # 20 Hz, 1 context + 4 future tubelets
CLIP_OFFSETS_DROID = (-3, 0, 3, 6, 9, 12, 15, 18, 21, 24)  # 15 Hz source subsampled to 5 Hz
CLIP_OFFSETS_GR1 = (-4, 0, 4, 8, 12, 16)  # 20 Hz, 1 context + 2 future tubelets
TUBELET_SIZE = 2


@dataclass(frozen=True)
class SampleSpec:
    """How samples are cut from episodes.

    Args:
        clip_offsets: frame offsets relative to the decision step (an even count: tubelets of 2).
        context_frames: leading clip frames that are observed (2 = one context tubelet).
        chunk: action-chunk length K (0: no actions, pretraining).
        decision_stride: decision steps every this many frames.
        action_stride: frames between consecutive chunk steps (1: every control step).
    """

    clip_offsets: tuple[int, ...] = CLIP_OFFSETS_LIBERO
    context_frames: int = 2
    chunk: int = field(kw_only=True)  # the model's (WAMConfig.chunk), given by every caller
    decision_stride: int = 1
    action_stride: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "clip_offsets", tuple(int(o) for o in self.clip_offsets))
        n = len(self.clip_offsets)
        if n % TUBELET_SIZE or self.context_frames % TUBELET_SIZE or not 0 < self.context_frames < n:
            raise ValueError(
                f"clip offsets {self.clip_offsets} / context_frames {self.context_frames}: expected an even number "
                f"of offsets and an even context_frames below it (tubelets of {TUBELET_SIZE} frames)"
            )
        if list(self.clip_offsets) != sorted(self.clip_offsets) or 0 not in self.clip_offsets:
            raise ValueError(f"clip offsets {self.clip_offsets} must be increasing and contain 0 (the decision step)")
        if self.decision_stride < 1 or self.action_stride < 1 or self.chunk < 0:
            raise ValueError(f"decision_stride/action_stride must be >= 1 and chunk >= 0 (got {self})")

    @property
    def context_tubelets(self) -> int:
        return self.context_frames // TUBELET_SIZE

    @property
    def future_tubelets(self) -> int:
        return (len(self.clip_offsets) - self.context_frames) // TUBELET_SIZE

    def decision_steps(self, length: int) -> range:
        return range(0, length, self.decision_stride)


def sample_id(episode_id: str, t: int) -> str:
    return f"{episode_id}/{t}"


def clip_indices(t: int, length: int, offsets: tuple[int, ...]) -> np.ndarray:
    return np.clip(np.asarray(offsets) + t, 0, length - 1)


def action_chunk(actions_TA: np.ndarray, t: int, chunk: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(K, A) actions from step t and the (K, A) validity mask (False past the end; rows repeat the last action)."""
    length, a = actions_TA.shape
    idx = t + stride * np.arange(chunk)
    valid_K = idx < length
    chunk_KA = actions_TA[np.minimum(idx, length - 1)].astype(np.float32)
    return chunk_KA, np.repeat(valid_K[:, None], a, axis=1)


def _hash_int(*parts: object) -> int:
    return int.from_bytes(hashlib.blake2b(repr(parts).encode(), digest_size=8).digest(), "little")


def choose_instruction(instructions: list[str], seed: int, sid: str) -> str:
    """One instruction per sample, fixed by (seed, sample id): identical in cached and online modes."""
    return instructions[_hash_int(seed, sid) % len(instructions)] if len(instructions) > 1 else instructions[0]


def clip_video(episode: Episode, t: int, spec: SampleSpec, views: list[str]) -> np.ndarray:
    """uint8 (V, T, C, H, W) clip of the given views at ``t + offsets``."""
    idx = clip_indices(t, episode.length, spec.clip_offsets)
    return np.stack([episode.frames[v][idx].transpose(0, 3, 1, 2) for v in views])


def low_dim_sample(episode: Episode, t: int, spec: SampleSpec, seed: int) -> dict:
    """Everything but the pixels / latents: id, instruction, raw state and (if chunk > 0) raw action chunk."""
    sid = sample_id(episode.episode_id, t)
    out = {
        K.SAMPLE_ID: sid,
        K.INSTRUCTION: choose_instruction(episode.instructions, seed, sid),
        K.STATE: episode.state[t].astype(np.float32),
    }
    if spec.chunk:
        out[K.ACTIONS], out[K.ACTION_MASK] = action_chunk(episode.actions, t, spec.chunk, spec.action_stride)
    return out


def augment_clip(
    video_VTCHW: torch.Tensor, rng: np.random.Generator, min_area: float = 0.95, max_degrees: float = 3.0
) -> torch.Tensor:
    """One random crop (area fraction in [min_area, 1], aspect kept) + one rotation in +/-max_degrees,
    shared across every frame and view, resampled back to (H, W); uint8 in, uint8 out."""
    import torch
    import torch.nn.functional as F

    v, t, c, h, w = video_VTCHW.shape
    scale = math.sqrt(rng.uniform(min_area, 1.0))
    angle = math.radians(rng.uniform(-max_degrees, max_degrees))
    # crop centre offset in normalized [-1, 1] coordinates, so that the crop stays inside the frame
    cx, cy = rng.uniform(-(1 - scale), 1 - scale), rng.uniform(-(1 - scale), 1 - scale)
    cos, sin = math.cos(angle) * scale, math.sin(angle) * scale
    theta = torch.tensor([[cos, -sin * h / w, cx], [sin * w / h, cos, cy]], dtype=torch.float32)
    x = video_VTCHW.reshape(v * t, c, h, w).float()
    grid = F.affine_grid(theta.expand(v * t, 2, 3), [v * t, c, h, w], align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    return out.round().clamp(0, 255).to(torch.uint8).reshape(v, t, c, h, w)
