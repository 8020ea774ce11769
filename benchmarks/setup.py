"""The benchmarked model + input sizes and their setup (model, encoder, batch-1 synthetic inputs).

Shared by ``benchmarks/latency.py`` (the deployment-latency protocol) and ``benchmarks/flops.py`` (the
reference configuration's FLOP count); the configurations live here once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from vjepa_wam.models import ActionExpertConfig, PredictorConfig, WorldActionModel
from vjepa_wam.models.config import WAMConfig
from vjepa_wam.models.inference import FastPolicyCore, InferenceOptions, reference_decision


@dataclass(frozen=True)
class LatencyConfig:
    """One benchmarked model + input size (batch 1, synthetic inputs).

    Args:
        name: label in the JSON.
        wam: the model (encoder and its input size, views, chunk, widths, predictor, expert, Euler steps); its text
            encoder fixes only the prompt width here (synthetic prompt features, nothing is loaded).
        text_tokens: prompt tokens (all valid: the prompt cache pads to the longest in a batch of 1).
    """

    name: str
    wam: WAMConfig
    text_tokens: int = 20


BIMANUAL_VIEWS = ["head", "left_wrist", "right_wrist"]
# Paper Table 6 setting (deployment profile): three 256 px views (head + two wrists), V-JEPA 2.1 ViT-L (16x16
# grid), predictor 24 x 1024 and expert 24 x 512 (reference sizes), chunk 32, bimanual 14-d actions and state, T5-XXL.
REFERENCE = LatencyConfig(
    "reference_3view_256px",
    WAMConfig(encoder="vjepa2_1_vitl16", image_size=256, views=BIMANUAL_VIEWS, state_dim=14, action_dim=14),
)
# CPU-sized: the same token layout (three views, 1 + 4 tubelets) on the tiny V-JEPA 2.1 (64 px, 8x8 grid).
CPU = LatencyConfig(
    "cpu_3view_64px",
    WAMConfig(
        encoder="vjepa2_1_tiny", text_encoder="minilm_l6", views=BIMANUAL_VIEWS, state_dim=14, action_dim=14, chunk=16,
        predictor=PredictorConfig(depth=4, dim=128, heads=2, head_dim=64, cond_heads=2),
        expert=ActionExpertConfig(depth=4, dim=128, heads=2, head_dim=64, cond_heads=2, mlp_hidden=512),
    ),
    text_tokens=16,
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
            steps=self.config.wam.euler_steps,
        )

    def fast_call(self, options: InferenceOptions) -> tuple[Callable[[], torch.Tensor], FastPolicyCore]:
        core = FastPolicyCore(self.model, self.encoder, options, euler_steps=self.config.wam.euler_steps)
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
    """Model + encoder of ``config.wam`` built on ``device`` (random init, fixed seed: identical in every process)."""
    wam = config.wam
    with torch.device(device):  # parameters initialized on the device itself (seconds faster on a GPU)
        encoder = wam.build_encoder(device)
    torch.manual_seed(seed)
    with torch.device(device):
        model = wam.build_model().eval()
    _randomize_zero_init(model, seed)
    gen = torch.Generator(device="cpu").manual_seed(seed + 1)
    views, side, text_dim = len(wam.views), encoder.contract.resolution, wam.text_dim()
    video = torch.randint(0, 256, (1, views, 2, 3, side, side), generator=gen, dtype=torch.uint8)
    pixels = encoder.preprocess(video) if device != "meta" else torch.empty(views, 3, 2, side, side)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen).to(device)

    tokens = config.text_tokens
    text, mask = rand(1, tokens, text_dim), torch.ones(1, tokens, dtype=torch.bool, device=device)
    return Setup(config, model, encoder, pixels.to(device), text, mask, rand(1, wam.state_dim),
                 rand(1, wam.chunk, wam.action_dim))
