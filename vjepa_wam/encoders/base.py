"""The frozen visual encoder interface and its preprocessing contract.

Every registry entry owns exactly one :class:`PreprocessContract`, used in every stage (latent caching,
online training, rollouts), for context and targets alike.  A family implements :meth:`embed`
(pixels -> patch tokens, before the transformer blocks) and :meth:`blocks_forward` (tokens -> features);
this base class implements the paper's two calls on top of them
(docs/reference.md "Frozen visual encoder call"):

* :meth:`encode_context`: future tokens are dropped right after patch embedding, so the transformer
  sees only the context tubelets and future pixels cannot influence the result;
* :meth:`encode_targets`: the whole clip is encoded, each token layer-normed over features (no affine),
  and the future positions kept.

Views are encoded independently (batch B*V) and the outputs re-ordered (tubelet, view, row, column).

Shape letters as in ``vjepa_wam/core/constants.py``; P = tubelets, h/w = latent grid.
"""

from __future__ import annotations

import abc
import hashlib
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.encoders.checkpoints import weights_digest


@dataclass(frozen=True)
class PreprocessContract:
    """How raw clips become encoder inputs and what comes out.

    Args:
        resolution: square input side in pixels (stretch-resize of every frame).
        mean: per-channel mean of pixels scaled to [0, 1].
        std: per-channel std of pixels scaled to [0, 1].
        patch_size: spatial patch (or spatial compression) size; grid = resolution // patch_size.
        tubelet_size: clip frames per latent tubelet (2 for every family, so token counts align).
        frames_per_tubelet: indices within each tubelet of the frames fed to the encoder
            ((0, 1) for video ViTs; (1,) for image encoders: the later frame of each pair).
        dim: output feature width.
        prefix_tokens: tokens (CLS, registers) dropped from the encoder output.
    """

    resolution: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    patch_size: int
    tubelet_size: int
    frames_per_tubelet: tuple[int, ...]
    dim: int
    prefix_tokens: int = 0

    def __post_init__(self) -> None:
        if self.resolution % self.patch_size:
            raise ValueError(f"resolution {self.resolution} is not a multiple of the patch size {self.patch_size}")
        if not self.frames_per_tubelet or not all(0 <= i < self.tubelet_size for i in self.frames_per_tubelet):
            raise ValueError(
                f"frames_per_tubelet {self.frames_per_tubelet} must index frames 0..{self.tubelet_size - 1} "
                "of a tubelet"
            )

    @property
    def grid(self) -> tuple[int, int]:
        side = self.resolution // self.patch_size
        return side, side

    def key(self) -> str:
        """Short stable hash of the contract, used in latent-cache directory names."""
        return hashlib.sha1(repr(sorted(asdict(self).items())).encode()).hexdigest()[:8]


class FrozenEncoder(nn.Module, abc.ABC):
    """A frozen visual encoder: eval mode, no gradients, weights rebuilt from (name, weights path).

    Subclasses implement :meth:`embed` and :meth:`blocks_forward`.
    """

    def __init__(self, name: str, contract: PreprocessContract, weights: str | None = None) -> None:
        super().__init__()
        self.name, self.contract, self.weights = name, contract, weights

    # -- to implement per family ---------------------------------------------------------------------
    @abc.abstractmethod
    def embed(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        """Normalized pixels (B, C, T', H, W) -> patch tokens (B, P*h*w, M) ordered (tubelet, row, col)."""

    @abc.abstractmethod
    def blocks_forward(self, tokens_BNM: torch.Tensor, tubelets: range) -> torch.Tensor:
        """Transformer over the kept tokens of tubelets ``tubelets`` -> features (B, N, D), prefix dropped."""

    # -- frozen behaviour --------------------------------------------------------------------------
    def freeze(self) -> FrozenEncoder:
        self.requires_grad_(False)
        return self.eval()

    def train(self, mode: bool = True) -> FrozenEncoder:  # always eval: frozen
        return super().train(False)

    def identity(self) -> dict:
        """What checkpoints and latent manifests record: enough to rebuild and to compare (weights by content)."""
        return {"name": self.name, "weights": self.weights, "weights_sha256": weights_digest(self.weights),
                "contract": asdict(self.contract), "key": self.contract.key()}

    # -- shared preprocessing and the two calls ----------------------------------------------------
    def preprocess(self, video_BVTCHW: torch.Tensor) -> torch.Tensor:
        """uint8 clip -> normalized encoder input (B*V, C, T', R, R) per the contract."""
        c = self.contract
        b, v, t, ch, hh, ww = video_BVTCHW.shape
        if t % c.tubelet_size:
            raise ValueError(f"clip has {t} frames, not a multiple of the tubelet size {c.tubelet_size} ({self.name})")
        x = video_BVTCHW.reshape(b * v, t // c.tubelet_size, c.tubelet_size, ch, hh, ww)
        x = x[:, :, list(c.frames_per_tubelet)].flatten(1, 2)  # (BV, T', C, H, W)
        x = x.flatten(0, 1).float().div(255.0)
        if (hh, ww) != (c.resolution, c.resolution):
            size = (c.resolution, c.resolution)
            x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
        mean = torch.tensor(c.mean, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(c.std, device=x.device).view(1, 3, 1, 1)
        x = ((x - mean) / std).unflatten(0, (b * v, -1))  # (BV, T', C, R, R)
        return x.transpose(1, 2).contiguous()

    def _tokens_per_tubelet(self) -> int:
        h, w = self.contract.grid
        return h * w

    def _reorder(self, feats_BVND: torch.Tensor, b: int, v: int) -> torch.Tensor:
        """(B*V, P*h*w, D) -> (B, P*V*h*w, D) ordered (tubelet, view, row, column)."""
        n_hw = self._tokens_per_tubelet()
        x = feats_BVND.unflatten(0, (b, v)).unflatten(2, (-1, n_hw))  # (B, V, P, hw, D)
        return x.transpose(1, 2).flatten(1, 3)

    @torch.no_grad()
    def encode_context(self, video_BVTCHW: torch.Tensor, context_tubelets: int) -> torch.Tensor:
        """Context latents (B, Nc, D): only the first ``context_tubelets`` reach the transformer."""
        b, v = video_BVTCHW.shape[:2]
        tokens = self.embed(self.preprocess(video_BVTCHW))
        kept = tokens[:, : context_tubelets * self._tokens_per_tubelet()]  # drop future tokens before the blocks
        return self._reorder(self.blocks_forward(kept, range(context_tubelets)), b, v)

    @torch.no_grad()
    def encode_targets(self, video_BVTCHW: torch.Tensor, context_tubelets: int) -> torch.Tensor:
        """Target latents (B, Nf, D): whole clip, per-token LayerNorm (no affine), future positions."""
        b, v = video_BVTCHW.shape[:2]
        tokens = self.embed(self.preprocess(video_BVTCHW))
        n_tubelets = tokens.shape[1] // self._tokens_per_tubelet()
        feats = self.blocks_forward(tokens, range(n_tubelets))
        feats = F.layer_norm(feats.float(), (feats.shape[-1],))
        return self._reorder(feats, b, v)[:, context_tubelets * v * self._tokens_per_tubelet() :]


class TubeletEncoder(FrozenEncoder):
    """A frozen encoder that maps every tubelet independently to its h x w token grid.

    Image ViTs (one frame per tubelet), the per-frame WAN VAE and the InternVideo3 tower (attention within
    each 2-frame temporal patch) are such encoders.  :meth:`embed` is a lossless pixel patchify, so the
    base class dropping future tokens before :meth:`blocks_forward` drops the future pixels themselves;
    :meth:`blocks_forward` reassembles the kept tubelets and encodes each with :meth:`encode_tubelets`.
    Patch token width M = C * F * p * p (F = frames fed per tubelet, p = patch size).
    """

    @abc.abstractmethod
    def encode_tubelets(self, pixels_NCFHW: torch.Tensor) -> torch.Tensor:
        """Normalized tubelets (N, C, F, R, R) -> features (N, h*w, D) in (row, column) order, prefix dropped."""

    def embed(self, pixels_BCTHW: torch.Tensor) -> torch.Tensor:
        c = self.contract
        p, f = c.patch_size, len(c.frames_per_tubelet)
        b, ch, t, hh, ww = pixels_BCTHW.shape
        x = pixels_BCTHW.reshape(b, ch, t // f, f, hh // p, p, ww // p, p)
        x = x.permute(0, 2, 4, 6, 1, 3, 5, 7)  # (B, P, h, w, C, F, p, p)
        return x.reshape(b, -1, ch * f * p * p)

    def blocks_forward(self, tokens_BNM: torch.Tensor, tubelets: range) -> torch.Tensor:
        c = self.contract
        p, f = c.patch_size, len(c.frames_per_tubelet)
        (gh, gw), b = c.grid, tokens_BNM.shape[0]
        x = tokens_BNM.reshape(b * len(tubelets), gh, gw, -1, f, p, p)
        x = x.permute(0, 3, 4, 1, 5, 2, 6).reshape(b * len(tubelets), -1, f, gh * p, gw * p)
        feats_NLD = self.encode_tubelets(x.contiguous())
        return feats_NLD.reshape(b, len(tubelets) * gh * gw, -1)
