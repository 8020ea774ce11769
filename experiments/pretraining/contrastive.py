"""InternVideo-like video-text pretraining: the video tower contrasted with frozen sentence embeddings of captions.

A clip's embedding is the mean of its tower tokens (every 2-frame tubelet encoded on its own, as the frozen encoder
does) through a linear projection; a caption's (``experiments.pretraining.corpus.caption``: the gripper's motion, what
it ends over, the objects on the table) is the masked mean of a frozen text encoder's tokens (MiniLM, the
project's ``minilm_l6``) through another projection.  Both are L2-normalized and trained with the symmetric
InfoNCE loss of a batch (CLIP's, InternVideo's video-text stage), with a learned temperature.  Caption embeddings
are computed once per distinct caption (the text encoder is frozen).  The exported encoder is the tower.

Shape letters as in ``vjepa_wam/core/constants.py``; E text width, J joint embedding width.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.encoders.base import FrozenEncoder, TubeletEncoder
from experiments.pretraining.base import PretrainObjective, trainable_encoder


class VideoTextObjective(PretrainObjective):
    """Video-text contrastive training of a tubelet video encoder (``internvideo3_tiny``).

    Args:
        encoder: registry name of the video tower.
        text_encoder: frozen text encoder registry name.
        embed_dim: joint embedding width J.
        temperature: initial softmax temperature (learned, clamped to >= 0.01).
    """

    def __init__(
        self,
        encoder: str = "internvideo3_tiny",
        text_encoder: str = "minilm_l6",
        embed_dim: int = 64,
        temperature: float = 0.07,
    ) -> None:
        super().__init__(encoder)
        from vjepa_wam.text import build_text_encoder, text_encoder_dim

        tower = trainable_encoder(encoder)
        if not isinstance(tower, TubeletEncoder) or self.contract.frames_per_tubelet != (0, 1):
            raise ValueError(f"the video_text objective trains 2-frame tubelet video towers; got {encoder!r}")
        self.tower = tower
        self.video_proj = nn.Linear(self.contract.dim, embed_dim)
        self.text_proj = nn.Linear(text_encoder_dim(text_encoder), embed_dim)
        self.log_scale = nn.Parameter(torch.tensor(math.log(1.0 / temperature)))
        self.text_encoder_name = text_encoder
        self._text = [build_text_encoder(text_encoder)]  # a list: not a submodule, never in the checkpoint
        self._captions: dict[str, torch.Tensor] = {}

    @torch.no_grad()
    def sentence_embeddings(self, captions: list[str]) -> torch.Tensor:
        """(B, E) masked-mean token features of the frozen text encoder, cached per caption."""
        missing = [c for c in dict.fromkeys(captions) if c not in self._captions]
        if missing:
            tokens, mask = self._text[0].encode(missing)
            pooled = tokens.sum(1) / mask.sum(1, keepdim=True).clamp_min(1)
            self._captions.update(zip(missing, pooled))
        return torch.stack([self._captions[c] for c in captions])

    def video_embeddings(self, video_BTCHW: torch.Tensor) -> torch.Tensor:
        tower = self.tower
        tokens = tower.embed(tower.preprocess(video_BTCHW[:, None]))
        tubelets = tokens.shape[1] // (self.contract.grid[0] * self.contract.grid[1])
        return tower.blocks_forward(tokens, range(tubelets)).mean(dim=1)

    def loss(self, batch: dict[str, Any], progress: float) -> dict[str, torch.Tensor]:
        video_BJ = F.normalize(self.video_proj(self.video_embeddings(batch["video"])), dim=-1)
        text_BJ = F.normalize(self.text_proj(self.sentence_embeddings(list(batch["caption"]))), dim=-1)
        logits = video_BJ @ text_BJ.T * self.log_scale.exp().clamp(max=100.0)
        same = torch.tensor([[a == b for b in batch["caption"]] for a in batch["caption"]])
        logits = logits.masked_fill(same & ~torch.eye(len(same), dtype=torch.bool), float("-inf"))  # duplicates
        labels = torch.arange(len(logits))
        loss = 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))
        accuracy = (logits.argmax(1) == labels).float().mean()
        return {"loss": loss, "retrieval_accuracy": accuracy, "temperature": 1.0 / self.log_scale.exp().detach()}

    def export(self) -> FrozenEncoder:
        return copy.deepcopy(self.tower).freeze()
