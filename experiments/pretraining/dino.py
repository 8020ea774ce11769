"""DINOv2 pretraining: self-distillation with no labels, from an EMA teacher, on multi-crop views of single frames.

Each clip gives one frame (the later of its first pair: what the image encoder sees per tubelet).  Two global crops
(``global_scale`` of the frame, at the contract's resolution) and ``local_crops`` local ones (``local_scale``, at
``local_size`` px), each flipped and colour-jittered.  The teacher (an EMA of the student, with its own heads) sees
the global crops; the student sees all of them, with a share of its global crops' patches replaced by a mask token.

* DINO loss: cross-entropy between the teacher's centred, sharpened prototype distribution of each global crop's
  image token (CLS plus the mean patch token: :meth:`DINOObjective.image_token`; temperature warming from
  ``teacher_temp[0]`` to ``[1]``) and the student's of every other crop;
* iBOT loss: the same between patch tokens, at the student's masked positions (its own heads);
* KoLeo: spreads the student's normalized image tokens of each global crop set (weight ``koleo_weight``);
* DINOv3's Gram anchoring (``gram_weight`` > 0): from ``gram_start`` of training on, the Gram matrix of the
  student's normalized patch features is pulled towards that of a frozen copy of the teacher taken then.

The exported encoder is the EMA teacher's backbone, as DINO releases it.  Shape letters: N images, L tokens,
K prototypes, C width.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from vjepa_wam.encoders.base import FrozenEncoder
from vjepa_wam.encoders.dino import DinoEncoder
from experiments.pretraining.base import PretrainObjective, ema_copy, ema_update, momentum_at, trainable_encoder


class DINOHead(nn.Module):
    """MLP -> L2-normalized bottleneck -> weight-normalized prototypes (the last layer's norm fixed at 1)."""

    def __init__(self, dim: int, prototypes: int, hidden: int, bottleneck: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, bottleneck)
        )
        self.last = nn.utils.parametrizations.weight_norm(nn.Linear(bottleneck, prototypes, bias=False))
        self.last.parametrizations.weight.original0.data.fill_(1.0)
        self.last.parametrizations.weight.original0.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.last(F.normalize(self.mlp(x), dim=-1))


def random_crops(
    images_NCHW: torch.Tensor, count: int, size: int, scale: tuple[float, float], generator: torch.Generator
) -> torch.Tensor:
    """``count`` random resized crops of every image, flipped half of the time: (count * N, C, size, size)."""
    from torchvision.ops import roi_align

    n, _, h, w = images_NCHW.shape
    m = n * count
    rand = lambda *shape: torch.rand(*shape, generator=generator)  # noqa: E731
    area = (scale[0] + (scale[1] - scale[0]) * rand(m)) * h * w
    aspect = torch.exp(math.log(3 / 4) + math.log(16 / 9) * rand(m))
    cw, ch = (area * aspect).sqrt().clamp(4, w), (area / aspect).sqrt().clamp(4, h)
    x0, y0 = rand(m) * (w - cw), rand(m) * (h - ch)
    index = torch.arange(n).repeat(count).float()
    boxes = torch.stack([index, x0, y0, x0 + cw, y0 + ch], dim=1)
    crops = roi_align(images_NCHW, boxes, output_size=size, spatial_scale=1.0, sampling_ratio=2, aligned=True)
    flip = rand(m) < 0.5
    return torch.where(flip[:, None, None, None], crops.flip(-1), crops)


def colour_jitter(images_NCHW: torch.Tensor, generator: torch.Generator, strength: float = 0.4) -> torch.Tensor:
    """Brightness, contrast and saturation jitter of [0, 1] images; grayscale a fifth of them."""
    n = images_NCHW.shape[0]
    factor = lambda: 1 + strength * (2 * torch.rand(n, 1, 1, 1, generator=generator) - 1)  # noqa: E731
    x = images_NCHW * factor()
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * factor() + mean
    gray = (x * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
    x = (x - gray) * factor() + gray
    x = torch.where(torch.rand(n, 1, 1, 1, generator=generator) < 0.2, gray.expand_as(x), x)
    return x.clamp(0, 1)


def koleo(features_NC: torch.Tensor) -> torch.Tensor:
    """Kozachenko-Leonenko entropy estimator loss: -mean log distance to the nearest other normalized feature."""
    x = F.normalize(features_NC, dim=-1)
    distances = torch.cdist(x, x) + torch.eye(len(x)) * 1e9
    return -torch.log(distances.min(dim=1).values + 1e-8).mean()


class DINOObjective(PretrainObjective):
    """DINOv2 (and DINOv3 Gram anchoring) pretraining of a :class:`~vjepa_wam.encoders.dino.DinoEncoder`.

    Args:
        encoder: registry name (``dinov2_tiny``, ``dinov3_tiny``).
        prototypes: prototypes K of the DINO and iBOT heads.
        head_hidden: head MLP width.
        bottleneck: head bottleneck width.
        local_crops: local crops per frame.
        local_size: local crop side in pixels.
        global_scale: area range of the global crops.
        local_scale: area range of the local crops.
        teacher_temp: teacher temperature at the start and after ``teacher_warmup`` of training.
        teacher_warmup: training fraction of the teacher-temperature warm-up.
        student_temp: student temperature.
        mask_ratio: range of the hidden share of a masked global crop's patches (iBOT).
        mask_probability: share of global crops that are masked.
        ibot_weight: weight of the iBOT loss.
        koleo_weight: weight of the KoLeo loss.
        gram_weight: weight of the Gram anchoring loss (0: off, DINOv2).
        gram_start: training fraction at which the Gram teacher is copied from the teacher.
        ema: teacher momentum at the start and at the end of training.
        center_momentum: momentum of the teacher's output centres.
        seed: seeds crops, jitter and masks.
    """

    def __init__(
        self,
        encoder: str = "dinov2_tiny",
        prototypes: int = 512,
        head_hidden: int = 128,
        bottleneck: int = 64,
        local_crops: int = 4,
        local_size: int = 32,
        global_scale: tuple[float, float] = (0.35, 1.0),
        local_scale: tuple[float, float] = (0.1, 0.35),
        teacher_temp: tuple[float, float] = (0.04, 0.07),
        teacher_warmup: float = 0.3,
        student_temp: float = 0.1,
        mask_ratio: tuple[float, float] = (0.1, 0.5),
        mask_probability: float = 0.5,
        ibot_weight: float = 1.0,
        koleo_weight: float = 0.1,
        gram_weight: float = 0.0,
        gram_start: float = 0.5,
        ema: tuple[float, float] = (0.992, 1.0),
        center_momentum: float = 0.9,
        seed: int = 0,
    ) -> None:
        super().__init__(encoder)
        student = trainable_encoder(encoder)
        if not isinstance(student, DinoEncoder):
            raise ValueError(f"the dino objective trains DINO encoders; {encoder!r} is a {type(student).__name__}")  # noqa: TRY004
        width = student.contract.dim
        self.student = student
        self.heads = nn.ModuleDict(
            {
                "dino": DINOHead(width, prototypes, head_hidden, bottleneck),
                "ibot": DINOHead(width, prototypes, head_hidden, bottleneck),
            }
        )
        self.teacher, self.teacher_heads = ema_copy(student), ema_copy(self.heads)
        self.gram_teacher = ema_copy(student) if gram_weight else None
        self.mask_token = nn.Parameter(torch.zeros(1, 1, 1, width))
        self.register_buffer("centers", torch.zeros(2, prototypes))
        self.register_buffer("gram_ready", torch.zeros((), dtype=torch.bool))
        self.local_crops, self.local_size = local_crops, local_size
        self.global_scale, self.local_scale = tuple(global_scale), tuple(local_scale)
        self.teacher_temp, self.teacher_warmup, self.student_temp = tuple(teacher_temp), teacher_warmup, student_temp
        self.mask_ratio, self.mask_probability = tuple(mask_ratio), mask_probability
        self.ibot_weight, self.koleo_weight, self.gram_weight, self.gram_start = (
            ibot_weight,
            koleo_weight,
            gram_weight,
            gram_start,
        )
        self.ema, self.center_momentum = tuple(ema), center_momentum
        self.generator = torch.Generator().manual_seed(seed)

    def tokens(
        self, encoder: DinoEncoder, images_NCHW: torch.Tensor, mask_Nhw: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Final-normed tokens (N, prefix + h*w, C) of normalized images, masked patches replaced by the mask token
        (timm's ``VisionTransformer``, DINOv2, and ``Eva`` with rotary positions, DINOv3)."""
        backbone = encoder.backbone
        x = backbone.patch_embed(images_NCHW)  # (N, h, w, C): timm's dynamic-size layout
        if mask_Nhw is not None:
            x = torch.where(mask_Nhw[..., None], self.mask_token.to(x.dtype), x)
        if getattr(backbone, "rope", None) is None:
            return backbone.norm(backbone.blocks(backbone.norm_pre(backbone.patch_drop(backbone._pos_embed(x)))))
        x, rope = backbone._pos_embed(x)
        x = backbone.norm_pre(x)
        for blk in backbone.blocks:
            x = blk(x, rope=rope)
        return backbone.norm(x)

    def image_token(self, tokens_NLC: torch.Tensor) -> torch.Tensor:
        """The image-level feature of the DINO loss and KoLeo: the CLS token plus the mean patch token.  With the
        registry's init (timm's CLS token at std 1e-6, two blocks) the CLS output alone hardly depends on the image
        (std 1e-5 across a batch): the teacher's distribution is then the same for every image, centring makes it
        uniform and the DINO loss stays at log K."""
        return tokens_NLC[:, 0] + tokens_NLC[:, self.contract.prefix_tokens:].mean(dim=1)

    def _normalize(self, images_NCHW: torch.Tensor) -> torch.Tensor:
        mean = torch.tensor(self.contract.mean).view(1, 3, 1, 1)
        std = torch.tensor(self.contract.std).view(1, 3, 1, 1)
        return (images_NCHW - mean) / std

    def _views(self, video_BTCHW: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        frames = video_BTCHW[:, self.contract.frames_per_tubelet[-1]].float() / 255.0  # the image encoder's frame
        size = self.contract.resolution
        globals_ = random_crops(frames, 2, size, self.global_scale, self.generator)
        locals_ = random_crops(frames, self.local_crops, self.local_size, self.local_scale, self.generator)
        jitter = lambda x: self._normalize(colour_jitter(x, self.generator))  # noqa: E731
        return jitter(globals_), jitter(locals_)

    def _masks(self, n: int, grid: tuple[int, int]) -> torch.Tensor:
        h, w = grid
        ratios = self.mask_ratio[0] + (self.mask_ratio[1] - self.mask_ratio[0]) * torch.rand(
            n, generator=self.generator
        )
        ratios = torch.where(torch.rand(n, generator=self.generator) < self.mask_probability, ratios, 0.0)
        return torch.rand(n, h, w, generator=self.generator) < ratios[:, None, None]

    def _teacher_probs(self, logits: torch.Tensor, which: int, temp: float) -> torch.Tensor:
        probs = F.softmax((logits - self.centers[which]) / temp, dim=-1)
        with torch.no_grad():
            self.centers[which].lerp_(logits.mean(dim=tuple(range(logits.dim() - 1))), 1 - self.center_momentum)
        return probs

    def loss(self, batch: dict[str, Any], progress: float) -> dict[str, torch.Tensor]:
        globals_, locals_ = self._views(batch["video"])
        n, prefix = batch["video"].shape[0], self.contract.prefix_tokens
        warm = min(1.0, progress / self.teacher_warmup) if self.teacher_warmup else 1.0
        temp = self.teacher_temp[0] + (self.teacher_temp[1] - self.teacher_temp[0]) * warm
        with torch.no_grad():
            teacher = self.tokens(self.teacher, globals_)
            t_img = self.teacher_heads["dino"](self.image_token(teacher))
            t_cls = self._teacher_probs(t_img, 0, temp).unflatten(0, (2, n))
            t_patch = self._teacher_probs(self.teacher_heads["ibot"](teacher[:, prefix:]), 1, temp)
        masks = self._masks(2 * n, self.contract.grid)
        student = self.tokens(self.student, globals_, masks)
        student_local = self.tokens(self.student, locals_)
        # (2 + locals, n, C)
        s_cls = torch.cat([self.image_token(student), self.image_token(student_local)]).unflatten(0, (-1, n))
        s_logp = F.log_softmax(self.heads["dino"](s_cls) / self.student_temp, dim=-1)
        pairs = [(-t_cls[i] * s_logp[v]).sum(-1).mean() for i in range(2) for v in range(len(s_logp)) if v != i]
        losses = {"loss_dino": torch.stack(pairs).mean()}
        hidden = masks.flatten(1)
        s_patch = F.log_softmax(self.heads["ibot"](student[:, prefix:][hidden]) / self.student_temp, dim=-1)
        losses["loss_ibot"] = (-t_patch[hidden] * s_patch).sum(-1).mean() if hidden.any() else student.sum() * 0
        losses["loss_koleo"] = torch.stack([koleo(s_cls[i]) for i in range(2)]).mean()
        losses["loss"] = (
            losses["loss_dino"] + self.ibot_weight * losses["loss_ibot"] + self.koleo_weight * losses["loss_koleo"]
        )
        if self.gram_teacher is not None and bool(self.gram_ready):
            losses["loss_gram"] = self._gram(student[:, prefix:], globals_)
            losses["loss"] = losses["loss"] + self.gram_weight * losses["loss_gram"]
        return losses

    def _gram(self, patches_NLC: torch.Tensor, globals_: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            anchor = F.normalize(self.tokens(self.gram_teacher, globals_)[:, self.contract.prefix_tokens :], dim=-1)
        own = F.normalize(patches_NLC, dim=-1)
        return (own @ own.transpose(1, 2) - anchor @ anchor.transpose(1, 2)).pow(2).mean()

    def after_step(self, progress: float) -> None:
        momentum = momentum_at(self.ema, progress)
        ema_update(self.teacher, self.student, momentum)
        ema_update(self.teacher_heads, self.heads, momentum)
        if self.gram_teacher is not None and not bool(self.gram_ready) and progress >= self.gram_start:
            self.gram_teacher.load_state_dict(self.teacher.state_dict())
            self.gram_ready.fill_(True)

    def export(self) -> FrozenEncoder:
        return copy.deepcopy(self.teacher).freeze()
