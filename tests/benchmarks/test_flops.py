"""The FLOP counter (CPU attention included), the closed-form decision count and the device tables."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from benchmarks.flops import (
    count_flops,
    decision_flops,
    device_peak_tflops,
    device_slug,
    expert_step_flops,
    predictor_flops,
)
from vjepa_wam.models.inference import FastPolicyCore, InferenceOptions, reference_decision


def test_linear_counts_two_flops_per_multiply_add():
    layer = torch.nn.Linear(48, 80)
    flops, out = count_flops(layer, torch.randn(3, 5, 48))
    assert out.shape == (3, 5, 80)
    assert flops == 2 * 15 * 48 * 80


@pytest.mark.parametrize("mask", [False, True])
def test_cpu_attention_is_counted_like_on_meta(mask):
    b, h, sq, sk, d = 2, 3, 7, 11, 16
    flops = {}
    for device in ("cpu", "meta"):
        q = torch.randn(b, h, sq, d, device=device)
        k = torch.randn(b, h, sk, d, device=device)
        m = torch.ones(b, 1, 1, sk, dtype=torch.bool, device=device) if mask else None
        flops[device], _ = count_flops(F.scaled_dot_product_attention, q, k, k, attn_mask=m)
    assert flops["cpu"] == flops["meta"] == 4 * b * h * sq * sk * d


def test_cpu_attention_backward_is_counted():
    q = torch.randn(1, 2, 8, 16, requires_grad=True)

    def fwd_bwd():
        F.scaled_dot_product_attention(q, q, q).sum().backward()

    flops, _ = count_flops(fwd_bwd)
    forward = 4 * 2 * 8 * 8 * 16
    assert flops == forward + int(2.5 * forward)  # backward: five matmuls of the forward's two


def test_closed_form_equals_counted_reference_decision(wam_factory, inputs_factory):
    from benchmarks.flops import ViTShape
    from vjepa_wam.encoders import build_encoder

    encoder = build_encoder("vjepa2_1_tiny")
    model = wam_factory(encoder="vjepa2_1_tiny", image_size=None)
    x = inputs_factory(model, b=1, padded=False)
    r = encoder.contract.resolution
    pixels = encoder.preprocess(torch.randint(0, 256, (1, 2, 2, 3, r, r), dtype=torch.uint8))
    args = (pixels, x["text"], x["mask"], x["state"], x["noise"])
    counted, _ = count_flops(reference_decision, model, encoder, *args)
    arch = encoder.vit.arch
    vit = ViTShape(arch.depth, arch.dim, int(arch.dim * arch.mlp_ratio), 3 * 2 * arch.patch_size**2)
    parts = decision_flops(model, x["text"].shape[1], 10, vit)
    assert parts["total"] == counted
    assert parts["total"] == parts["encoder"] + parts["predictor"] + parts["expert"]


def test_optimized_core_saves_the_skipped_work(wam, inputs_factory):
    """With the rewrites off the core does the reference work; with them on, strictly less."""
    x = inputs_factory(wam, b=1, padded=False)
    ref, _ = count_flops(reference_decision, wam, None, x["context"], x["text"], x["mask"], x["state"], x["noise"])
    core = FastPolicyCore(wam, None, InferenceOptions(), euler_steps=10)
    core.set_prompt(x["text"], None)
    fast, _ = count_flops(core, x["context"], x["state"], x["noise"])
    keep_all = FastPolicyCore(
        wam, None, InferenceOptions(skip_future_head=False, cache_prompt=False, precompute_time=False), euler_steps=10)
    keep_all.set_prompt(x["text"], None)
    assert count_flops(keep_all, x["context"], x["state"], x["noise"])[0] == ref
    assert 0 < fast < ref
    assert predictor_flops(wam, x["text"].shape[1]) > expert_step_flops(wam, x["text"].shape[1]) > 0


@pytest.mark.parametrize(
    "name, slug, bf16",
    [
        ("NVIDIA H100 80GB HBM3", "h100", 989.0),
        ("NVIDIA H100 PCIe", "h100", 756.0),
        ("NVIDIA H200", "h200", 989.0),
        ("NVIDIA GeForce RTX 4090", "nvidia_geforce_rtx_4090", 165.2),
        ("Some Future GPU", "some_future_gpu", None),
    ],
)
def test_device_tables(name, slug, bf16):
    assert device_slug(name) == slug
    assert device_peak_tflops(name, "bfloat16") == bf16
    assert device_slug(None) == "cpu"
