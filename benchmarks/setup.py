"""The benchmarked model + input sizes and their setup (model, encoder, batch-1 synthetic inputs).

Shared by ``benchmarks/latency.py`` (the deployment-latency protocol) and ``benchmarks/flops.py`` (the
reference configuration's FLOP count); the configurations live here once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from vjepa_wam.models import ActionExpertConfig, PredictorConfig, TokenGeometry, WorldActionModel
from vjepa_wam.models.inference import FastPolicyCore, InferenceOptions, reference_decision


@dataclass(frozen=True)
class LatencyConfig:
    """One benchmarked model + input size (batch 1, one context tubelet, synthetic inputs).

    Args:
        name: label in the JSON.
        encoder: encoder registry name; ``resolution`` overrides its input side (the grid follows).
        resolution: input side in pixels of every view.
        views: camera views.
        future_tubelets: predicted tubelets (future queries of the predictor).
        chunk: action chunk length.
        action_dim: action dims.
        state_dim: state dims.
        text_dim: text-encoder width (4096: T5-XXL).
        text_tokens: prompt tokens (all valid: the prompt cache pads to the longest in a batch of 1).
        predictor: PredictorConfig overrides.
        expert: ActionExpertConfig overrides.
        euler_steps: Euler steps of the sampler (the paper's 10).
    """

    name: str
    encoder: str
    resolution: int
    views: int = 3
    future_tubelets: int = 4
    chunk: int = 32
    action_dim: int = 14
    state_dim: int = 14
    text_dim: int = 4096
    text_tokens: int = 20
    predictor: dict = field(default_factory=dict)
    expert: dict = field(default_factory=dict)
    euler_steps: int = 10


# Paper Table 6 setting (deployment profile): three 256 px views (head + two wrists), V-JEPA 2.1 ViT-L (16x16
# grid), predictor 24 x 1024 and expert 24 x 512 (reference sizes), chunk 32, bimanual 14-d actions and state.
REFERENCE = LatencyConfig("reference_3view_256px", "vjepa2_1_vitl16", 256)
# CPU-sized: the same token layout (three views, 1 + 4 tubelets) on the tiny V-JEPA 2.1 (64 px, 8x8 grid).
CPU = LatencyConfig(
    "cpu_3view_64px", "vjepa2_1_tiny", 64, chunk=16, text_dim=384, text_tokens=16,
    predictor={"depth": 4, "dim": 128, "heads": 2, "head_dim": 64, "cond_heads": 2},
    expert={"depth": 4, "dim": 128, "heads": 2, "head_dim": 64, "cond_heads": 2, "mlp_hidden": 512},
)  # fmt: skip
CONFIGS = {c.name: c for c in (REFERENCE, CPU)}


@dataclass
class Setup:
    """A freshly built model, encoder and batch-1 synthetic inputs on one device."""

    config: LatencyConfig
    model: WorldActionModel
    encoder: torch.nn.Module
    pixels_XCTHW: torch.Tensor
    text_BLE: torch.Tensor
    text_mask_BL: torch.Tensor
    state_BS: torch.Tensor
    noise_BKA: torch.Tensor

    def to(self, dtype: torch.dtype) -> Setup:
        """Cast weights and float inputs in place (the noise stays fp32: the Euler state is fp32)."""
        self.model.to(dtype)
        self.encoder.to(dtype)
        self.pixels_XCTHW, self.text_BLE, self.state_BS = (
            t.to(dtype) for t in (self.pixels_XCTHW, self.text_BLE, self.state_BS)
        )
        return self

    def reference_call(self) -> Callable[[], torch.Tensor]:
        noise = self.noise_BKA.to(self.text_BLE.dtype)  # the reference Euler loop runs in the model dtype
        return lambda: reference_decision(
            self.model, self.encoder, self.pixels_XCTHW, self.text_BLE, self.text_mask_BL, self.state_BS, noise,
            steps=self.config.euler_steps,
        )

    def fast_call(self, options: InferenceOptions) -> tuple[Callable[[], torch.Tensor], FastPolicyCore]:
        core = FastPolicyCore(self.model, self.encoder, options, euler_steps=self.config.euler_steps)
        core.set_prompt(self.text_BLE, self.text_mask_BL)
        return (lambda: core(self.pixels_XCTHW, self.state_BS, self.noise_BKA)), core


def _randomize_zero_init(model: torch.nn.Module, seed: int) -> None:
    """Zero-initialized gates / queries get small random values, so every path of the untrained model carries
    signal and the numerics comparison sees the predictor and the interface (timing is unaffected)."""
    params = [p for p in model.parameters() if p.dim() > 0 and p.device.type != "meta"]
    if not params:
        return
    gen = torch.Generator(device=params[0].device).manual_seed(seed)
    with torch.no_grad():
        for p in params:
            if not bool(p.any()):
                p.normal_(0.0, 0.02, generator=gen)


def build_setup(config: LatencyConfig, device: str, seed: int = 0) -> Setup:
    """Model + encoder built on ``device`` (random init, fixed seed: identical in every process)."""
    from vjepa_wam.encoders import build_encoder

    c = config
    with torch.device(device):  # parameters initialized on the device itself (seconds faster on a GPU)
        encoder = build_encoder(c.encoder, device=device, resolution=c.resolution)
    grid = encoder.contract.grid
    geometry = TokenGeometry(c.views, grid, 1, c.future_tubelets)
    torch.manual_seed(seed)
    with torch.device(device):
        model = WorldActionModel(
            encoder.contract.dim, c.text_dim, c.state_dim, c.action_dim, c.chunk, geometry,
            PredictorConfig(**c.predictor), ActionExpertConfig(**c.expert),
        ).eval()  # fmt: skip
    _randomize_zero_init(model, seed)
    gen = torch.Generator(device="cpu").manual_seed(seed + 1)
    video = torch.randint(0, 256, (1, c.views, 2, 3, c.resolution, c.resolution), generator=gen, dtype=torch.uint8)
    pixels = encoder.preprocess(video) if device != "meta" else torch.empty(c.views, 3, 2, c.resolution, c.resolution)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen).to(device)

    text, mask = rand(1, c.text_tokens, c.text_dim), torch.ones(1, c.text_tokens, dtype=torch.bool, device=device)
    return Setup(c, model, encoder, pixels.to(device), text, mask, rand(1, c.state_dim), rand(1, c.chunk, c.action_dim))
