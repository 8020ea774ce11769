"""FLOP counting for the benchmarks: a counter, a closed-form count of one decision, device peaks.

* :func:`count_flops` runs a function under ``torch.utils.flop_counter.FlopCounterMode`` (matmuls,
  convolutions and attention; element-wise work is not counted, the usual convention), with the CPU flash
  attention kernels added to its table (PyTorch counts them only on CUDA / meta).
* :func:`decision_flops` is the same count in closed form for one imagine-then-act decision of the
  reference path (encoder context pass + predictor + ``steps`` expert evaluations), broken down by part:
  it explains where the ~4.7 TFLOP of a three-view 256 px decision go.
* :data:`PEAK_TFLOPS` / :func:`device_peak_tflops`: dense tensor-core peaks from the vendors' data sheets;
  :func:`measure_cpu_peak_tflops` measures a matmul peak in-process (reported as measured, not a spec).

    python benchmarks/flops.py     # prints the reference three-view 256 px count (counted on the meta device)
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

# Dense (no sparsity) peaks in TFLOP/s, by substring of torch.cuda.get_device_name(); first match wins.
PEAK_TFLOPS: list[tuple[str, dict[str, float]]] = [
    ("H100 PCIe", {"bfloat16": 756.0, "float32": 51.0}),
    ("H100 NVL", {"bfloat16": 835.0, "float32": 60.0}),
    ("H100", {"bfloat16": 989.0, "float32": 67.0}),  # SXM
    ("H200", {"bfloat16": 989.0, "float32": 67.0}),
    ("H20", {"bfloat16": 148.0, "float32": 44.0}),
    ("A100", {"bfloat16": 312.0, "float32": 19.5}),
    ("L40S", {"bfloat16": 362.0, "float32": 91.6}),
    ("RTX 4090", {"bfloat16": 165.2, "float32": 82.6}),
]


def device_peak_tflops(device_name: str, dtype: str) -> float | None:
    """Data-sheet dense peak of a CUDA device for ``dtype`` ("bfloat16" | "float32"); None when unknown."""
    for key, peaks in PEAK_TFLOPS:
        if key.lower() in device_name.lower():
            return peaks.get(dtype)
    return None


def device_slug(device_name: str | None) -> str:
    """``cpu``, ``h100``, ``h200`` or a slug of the CUDA device name (file names of the results)."""
    if device_name is None:
        return "cpu"
    for short in ("h100", "h200"):
        if short in device_name.lower():
            return short
    return re.sub(r"[^a-z0-9]+", "_", device_name.lower()).strip("_")


def measure_cpu_peak_tflops(dtype: torch.dtype = torch.float32, size: int = 1024, seconds: float = 1.0) -> float:
    """Best square-matmul throughput on this CPU in ``dtype`` over about ``seconds`` (TFLOP/s)."""
    a = torch.randn(size, size).to(dtype)
    b = torch.randn(size, size).to(dtype)
    torch.mm(a, b)
    best, start = float("inf"), time.perf_counter()
    while time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * size**3 / best / 1e12


# -- the counter ------------------------------------------------------------------------------------------
def _cpu_flash_fwd(q_shape, k_shape, v_shape, *args, out_shape=None, **kwargs) -> int:
    from torch.utils.flop_counter import sdpa_flop_count

    return sdpa_flop_count(q_shape, k_shape, v_shape)


def _cpu_flash_bwd(grad_out_shape, q_shape, k_shape, v_shape, *args, out_shape=None, **kwargs) -> int:
    from torch.utils.flop_counter import sdpa_backward_flop_count

    return sdpa_backward_flop_count(grad_out_shape, q_shape, k_shape, v_shape)


def _custom_mapping() -> dict:
    aten = torch.ops.aten
    return {
        aten._scaled_dot_product_flash_attention_for_cpu: _cpu_flash_fwd,
        aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_flash_bwd,
    }


def count_flops(fn: Callable, *args: object, **kwargs: object) -> tuple[int, object]:
    """(FLOPs counted while running ``fn(*args, **kwargs)``, its result)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False, custom_mapping=_custom_mapping()) as counter:
        result = fn(*args, **kwargs)
    return int(counter.get_total_flops()), result


# -- closed form ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViTShape:
    """What the closed form needs of a ViT encoder.

    Args:
        depth: blocks.
        dim: width.
        mlp_hidden: MLP hidden width.
        patch_volume: input values per token (channels x tubelet frames x patch x patch).
    """

    depth: int
    dim: int
    mlp_hidden: int
    patch_volume: int


def _attention_block(n: int, keys: int, dim: int, inner: int) -> int:
    """q/k/v + output projections and the two attention matmuls of n queries over ``keys`` keys."""
    return 2 * n * dim * 3 * inner + 4 * n * keys * inner + 2 * n * inner * dim


def _cross(n: int, cond: int, dim: int, inner: int) -> int:
    """Cross-attention of n tokens to ``cond`` condition tokens: q, kv, the two matmuls, output."""
    return 2 * n * dim * inner + 2 * cond * dim * 2 * inner + 4 * n * cond * inner + 2 * n * inner * dim


def encoder_context_flops(vit: ViTShape, tokens_per_view: int, views: int) -> int:
    n, d = tokens_per_view, vit.dim
    per_view = 2 * n * vit.patch_volume * d + vit.depth * (_attention_block(n, n, d, d) + 4 * n * d * vit.mlp_hidden)
    return views * per_view


def predictor_flops(model, text_tokens: int, future_head: bool = True) -> int:
    """One predictor pass of ``model`` (a WorldActionModel), batch 1, its condition projection included."""
    p, g = model.predictor.cfg, model.geometry
    n = g.context_tokens + (g.future_tokens if p.future_queries else 0)
    inner, cond = p.heads * p.head_dim, text_tokens + 1
    enc_dim = model.predictor.context_proj.in_features
    text_dim = model.predictor.condition.text[1].in_features
    state_dim = model.predictor.condition.state[1].in_features
    per_layer = _attention_block(n, n, p.dim, inner) + _cross(n, cond, p.dim, p.cond_heads * p.head_dim)
    per_layer += 4 * n * p.dim * int(p.dim * p.mlp_ratio)
    total = (
        2 * g.context_tokens * enc_dim * p.dim + 2 * (text_tokens * text_dim + state_dim) * p.dim + p.depth * per_layer
    )
    if future_head and p.future_queries:
        total += 2 * g.future_tokens * p.dim * enc_dim
    return total


def expert_step_flops(model, text_tokens: int) -> int:
    """One velocity evaluation of the expert (batch 1), condition K/V recomputed as in the reference."""
    e, g, k = model.expert.cfg, model.geometry, model.expert.chunk
    inner, a = e.heads * e.head_dim, model.expert.action_dim
    per_layer = 2 * e.dim * 6 * e.dim + _attention_block(k, g.context_tokens + k, e.dim, inner)
    per_layer += _cross(k, text_tokens + 1, e.dim, e.cond_heads * e.head_dim) + 6 * k * e.dim * e.mlp_hidden
    io = 2 * k * 2 * a * e.dim + 2 * (e.time_embed_dim * e.dim + e.dim * e.dim) + 4 * e.dim * e.dim + 2 * k * e.dim * a
    return e.depth * per_layer + io


def decision_flops(model, text_tokens: int, steps: int = 10, vit: ViTShape | None = None) -> dict[str, int]:
    """Closed-form FLOPs of one reference decision at batch 1, by part (``vit`` None: latents given)."""
    g = model.geometry
    text_dim = model.expert.condition.text[1].in_features
    state_dim = model.expert.condition.state[1].in_features
    parts = {
        "encoder": 0
        if vit is None
        else encoder_context_flops(vit, g.grid[0] * g.grid[1] * g.context_tubelets, g.views),
        "predictor": predictor_flops(model, text_tokens),
        "expert": 2 * (text_tokens * text_dim + state_dim) * model.expert.cfg.dim
        + steps * expert_step_flops(model, text_tokens),
    }
    parts["total"] = sum(parts.values())
    return parts


def setup_decision_flops(setup, steps: int = 10) -> dict[str, int]:
    """:func:`decision_flops` of a :class:`benchmarks.setup.Setup` (its configs use V-JEPA encoders: ``vit.arch``)."""
    arch = setup.encoder.vit.arch
    vit = ViTShape(arch.depth, arch.dim, int(arch.dim * arch.mlp_ratio), 3 * arch.tubelet_size * arch.patch_size**2)
    return decision_flops(setup.model, setup.config.text_tokens, steps, vit)


def main() -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.setup import REFERENCE, build_setup

    setup = build_setup(REFERENCE, "meta")
    counted, _ = count_flops(setup.reference_call())
    print(f"reference three-view 256 px decision: {counted / 1e12:.3f} TFLOP counted on the meta device")
    for part, value in setup_decision_flops(setup).items():
        print(f"  closed form {part:9s} {value / 1e12:.3f} TFLOP")


if __name__ == "__main__":
    main()
