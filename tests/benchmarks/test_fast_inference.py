"""FastPolicyCore computes the reference decision: every switch in fp32 (tight), bf16 (loose), with an encoder."""

from __future__ import annotations

import itertools

import pytest
import torch

from vjepa_wam.encoders import build_encoder
from vjepa_wam.models.flow import euler_sample, flow_time
from vjepa_wam.models.inference import (
    FastPolicyCore,
    HostToDeviceProbe,
    InferenceOptions,
    Prompt,
    encode_context_pixels,
    reference_decision,
)
from vjepa_wam.nn.rope import grid_coords

SWITCHES = ("cached_interface", "cache_prompt", "precompute_time", "skip_future_head")


def reference(model, x, cached: bool = True, encoder=None, inputs=None) -> torch.Tensor:
    first = x["context"] if inputs is None else inputs
    return reference_decision(model, encoder, first, x["text"], x["mask"], x["state"], x["noise"], cached=cached)


def fast(model, x, encoder=None, inputs=None, **options) -> torch.Tensor:
    core = FastPolicyCore(model, encoder, InferenceOptions(**options), euler_steps=10)
    core.set_prompt(x["text"], x["mask"])
    return core(x["context"] if inputs is None else inputs, x["state"], x["noise"])


@pytest.mark.parametrize("values", list(itertools.product([False, True], repeat=len(SWITCHES))))
def test_every_switch_combination_matches_reference_fp32(wam, inputs, values):
    options = dict(zip(SWITCHES, values))
    expected = reference(wam, inputs)
    got = fast(wam, inputs, **options)
    assert got.dtype == torch.float32 and got.shape == expected.shape
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


def test_reference_depends_on_context_and_prompt(wam, inputs):
    """Guards the comparisons above: the actions really read the predictor interface and the prompt."""
    base = reference(wam, inputs)
    moved = dict(inputs, context=torch.randn_like(inputs["context"]))
    reprompted = dict(inputs, text=inputs["text"].flip(1))
    assert (reference(wam, moved) - base).abs().max() > 0.05
    assert (reference(wam, reprompted) - base).abs().max() > 0.05


def test_uncached_interface_matches_naive_sampler(wam, inputs):
    torch.testing.assert_close(fast(wam, inputs, cached_interface=False), reference(wam, inputs, cached=False))


@pytest.mark.parametrize("skip", [False, True])
def test_interface_and_future_head(wam, inputs, skip):
    core = FastPolicyCore(wam, None, InferenceOptions(skip_future_head=skip), euler_steps=10)
    core.set_prompt(inputs["text"], inputs["mask"])
    ref = wam.predictor(inputs["context"], inputs["text"], inputs["mask"], inputs["state"])
    ctx = core.context(inputs["context"], inputs["state"])
    assert len(ctx.joint) == len(ref.interface)
    for joint, (rk, rv) in zip(ctx.joint, ref.interface):
        torch.testing.assert_close(joint.k_ctx, rk, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(joint.v_ctx, rv, atol=1e-6, rtol=1e-5)
    if skip:
        assert ctx.future_BND is None and core.last_future_BND is None
    else:
        torch.testing.assert_close(core.last_future_BND, ref.future_BND, atol=1e-6, rtol=1e-5)


def test_public_velocity_integrates_to_the_decision_and_is_differentiable(wam, inputs):
    """``context`` + ``velocity`` are the decision's own pieces: Euler over them is the decision, and a guided
    sampler can differentiate the velocity in the action argument over the cached (gradient-free) context."""
    core = FastPolicyCore(wam, None, InferenceOptions(), euler_steps=10)
    core.set_prompt(inputs["text"], inputs["mask"])
    ctx = core.context(inputs["context"], inputs["state"])
    manual = euler_sample(lambda x, i: core.velocity(x, i, ctx), inputs["noise"], core.euler_steps)
    torch.testing.assert_close(manual, core(inputs["context"], inputs["state"], inputs["noise"]), atol=0, rtol=0)
    x = inputs["noise"].clone().requires_grad_(True)
    v = core.velocity(x, 3, ctx)
    (grad,) = torch.autograd.grad(v.square().sum(), x)
    assert grad.shape == x.shape and grad.abs().sum() > 0
    assert not any(p.grad is not None for p in core.parameters())
    torch.testing.assert_close(core.velocity(inputs["noise"], 3, ctx), v.detach(), atol=1e-6, rtol=1e-6)
    tau = flow_time(3, core.euler_steps, 2)  # the same velocity at any flow time, from the core and the model
    model_velocity = wam.velocity_fn(inputs["context"], inputs["text"], inputs["mask"], inputs["state"])
    torch.testing.assert_close(core.velocity_fn(ctx)(inputs["noise"], tau), v.detach(), atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(model_velocity(inputs["noise"], tau), v.detach(), atol=1e-5, rtol=1e-5)
    x = inputs["noise"].clone().requires_grad_(True)
    (model_grad,) = torch.autograd.grad(model_velocity(x, tau).square().sum(), x)
    torch.testing.assert_close(model_grad, grad, atol=1e-5, rtol=1e-5)


def test_a_batch_of_cached_prompts_equals_each_prompt_alone(wam, inputs):
    """Per-prompt caches stacked into one batch (a server's mixed clients) give each row's own decision."""
    core = FastPolicyCore(wam, None, InferenceOptions(), euler_steps=10)
    rows = []
    for b in range(2):
        n = int(inputs["mask"][b].sum())
        rows.append(core.prompt(inputs["text"][b : b + 1, :n], inputs["mask"][b : b + 1, :n]))
    assert rows[0].mask_BL is None  # one prompt's valid tokens alone: no mask
    stacked = Prompt.stack(rows)
    torch.testing.assert_close(stacked.mask_BL, inputs["mask"], atol=0, rtol=0)
    got = core(inputs["context"], inputs["state"], inputs["noise"], prompt=stacked)
    torch.testing.assert_close(got, reference(wam, inputs), atol=1e-5, rtol=1e-5)
    for b in range(2):
        one = {k: inputs[k][b : b + 1] for k in ("context", "state", "noise")}
        alone = core(one["context"], one["state"], one["noise"], prompt=rows[b])
        torch.testing.assert_close(alone, got[b : b + 1], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("sdpa", ["math", "fused"])
def test_sdpa_modes(wam, inputs, sdpa):
    torch.testing.assert_close(fast(wam, inputs, sdpa=sdpa), reference(wam, inputs), atol=1e-5, rtol=1e-5)


def test_bf16_weights_close_to_fp32_reference(wam, inputs):
    expected = reference(wam, inputs)
    core = FastPolicyCore(wam, None, InferenceOptions(dtype="bfloat16"), euler_steps=10)
    core.set_prompt(inputs["text"], inputs["mask"])
    got = core(inputs["context"], inputs["state"], inputs["noise"])
    assert next(core.model.parameters()).dtype == torch.bfloat16
    assert next(wam.parameters()).dtype == torch.float32  # the caller's model was copied, not cast
    err = (got - expected).abs().max()
    assert 0 < err < 0.05 * expected.abs().max()


def test_prompt_cache_follows_a_new_prompt(wam, inputs_factory):
    first, second = inputs_factory(wam, seed=3, padded=False), inputs_factory(wam, seed=4, padded=True)
    core = FastPolicyCore(wam, None, InferenceOptions(), euler_steps=10)
    core.set_prompt(first["text"], first["mask"])  # all valid: the mask is dropped
    assert core._prompt.mask_BL is None and core._prompt.kv.predictor.mask_BL is None
    torch.testing.assert_close(core(first["context"], first["state"], first["noise"]), reference(wam, first))
    core.set_prompt(second["text"], second["mask"])
    got = core(second["context"], second["state"], second["noise"])
    torch.testing.assert_close(got, reference(wam, second), atol=1e-5, rtol=1e-5)


def test_with_tiny_encoder_matches_reference(wam_factory, inputs_factory):
    encoder = build_encoder("vjepa2_1_tiny")
    model = wam_factory(encoder="vjepa2_1_tiny", image_size=None)
    x = inputs_factory(model)
    r = encoder.contract.resolution
    video = torch.randint(0, 256, (2, 2, 2, 3, r, r), generator=torch.Generator().manual_seed(5), dtype=torch.uint8)
    pixels = encoder.preprocess(video)
    context = encoder.encode_context(video, 1)
    torch.testing.assert_close(encode_context_pixels(encoder, pixels, 2), context, atol=0, rtol=0)
    expected = reference(model, x, encoder=encoder, inputs=pixels)
    torch.testing.assert_close(fast(model, x, encoder=encoder, inputs=pixels), expected, atol=1e-5, rtol=1e-5)
    bf16 = fast(model, x, encoder=encoder, inputs=pixels, dtype="bfloat16")
    assert (bf16 - expected).abs().max() < 0.05 * expected.abs().max()


@pytest.mark.integration
def test_compiled_core_matches_reference(wam, inputs):
    expected = reference(wam, inputs)
    core = FastPolicyCore(wam, None, InferenceOptions(compile=True), euler_steps=10)
    core.set_prompt(inputs["text"], inputs["mask"])
    for _ in range(2):  # the second call runs the compiled graphs
        got = core(inputs["context"], inputs["state"], inputs["noise"])
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)


def test_user_errors(wam, inputs):
    with pytest.raises(ValueError, match="dtype"):
        InferenceOptions(dtype="float16")
    with pytest.raises(ValueError, match="sdpa"):
        InferenceOptions(sdpa="flash3")
    core = FastPolicyCore(wam, None, InferenceOptions(), euler_steps=10)
    with pytest.raises(ValueError, match="set_prompt"):
        core(inputs["context"], inputs["state"], inputs["noise"])
    core.set_prompt(inputs["text"][:1], inputs["mask"][:1])
    with pytest.raises(ValueError, match="prompt batch 1 != state batch 2"):
        core(inputs["context"], inputs["state"], inputs["noise"])
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            FastPolicyCore(wam, None, InferenceOptions(cuda_graphs=True), euler_steps=10)


def test_host_to_device_probe():
    """The check that keeps host-copying encoders out of a CUDA graph ('meta' stands in for the GPU here)."""
    with HostToDeviceProbe("meta") as probe:
        torch.ones(3, device="meta").copy_(torch.ones(3))
    assert probe.found
    with HostToDeviceProbe("meta") as probe:
        torch.ones(3, device="meta") * torch.tensor(2.0) + 1  # a 0-d host scalar is no copy
    assert not probe.found


def test_bf16_model_keeps_fp32_rope_coordinates(wam_factory):
    """``Module.to(bf16)`` must not round the predictor's coordinates or RoPE tables (14x14 grid)."""
    model = wam_factory(image_size=112)  # dinov2_tiny: 8 px patches
    reference_cos = model.predictor.rope_cos.clone()
    model.to(torch.bfloat16)
    assert model.predictor.coords_N3.dtype == torch.float32 and model.predictor.rope_cos.dtype == torch.float32
    g = model.geometry
    exact = grid_coords(range(g.context_tubelets + g.future_tubelets), g.views, g.grid, 16)
    torch.testing.assert_close(model.predictor.coords_N3, exact, atol=0, rtol=0)
    torch.testing.assert_close(model.predictor.rope_cos, reference_cos, atol=0, rtol=0)
    core = FastPolicyCore(model, None, InferenceOptions(dtype="bfloat16"), euler_steps=10)
    assert core.model is model and core.model.predictor.rope_cos.dtype == torch.float32


@pytest.mark.parametrize("name", ["vjepa2_1_tiny", "vjepa2_1_tiny_p16"])
def test_encoder_token_coordinates_are_a_device_buffer(name):
    """The V-JEPA encoder's RoPE coordinates come from a buffer on its device (no host copy per call: a CUDA graph
    captures the encoder pass), equal the grid the encoder was trained on, and survive a bf16 cast exactly."""
    encoder = build_encoder(name)
    arch, grid = encoder.vit.arch, encoder.contract.grid
    for tubelets in (range(1), range(3), range(1, 3)):
        torch.testing.assert_close(encoder.token_coords(tubelets), grid_coords(tubelets, 1, grid, arch.canonical_grid),
                                   atol=0, rtol=0)
    meta = build_encoder(name, device="meta")
    tokens = torch.zeros(1, grid[0] * grid[1], arch.dim, device="meta")
    with HostToDeviceProbe("meta") as probe:
        meta.blocks_forward(tokens, range(1))
    assert not probe.found
    cast = build_encoder(name).to(torch.bfloat16)
    torch.testing.assert_close(cast.token_coords(range(2)), grid_coords(range(2), 1, grid, arch.canonical_grid),
                               atol=0, rtol=0)
