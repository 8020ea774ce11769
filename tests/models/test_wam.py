"""Model-zoo semantics: masking, gradients through the interface, cached sampler, RoPE, overfitting."""

from __future__ import annotations

import pytest
import torch

from tests.models.tiny import ACTION_DIM, CHUNK, randomize_zero_inits, tiny_batch, tiny_wam
from vjepa_wam.core import constants as K
from vjepa_wam.nn.rope import apply_rope_3d, grid_coords


def _interface(model, batch):
    return model.predictor(batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])


def test_action_tokens_never_change_predictor_outputs_or_interface():
    model = tiny_wam()
    randomize_zero_inits(model)
    batch = tiny_batch(model)
    out_a = _interface(model, batch)
    # the expert reads the interface; running it with different action inputs must not touch the predictor
    cond = model.expert.condition_kv(model.expert.prompt_kv(batch[K.TEXT_TOKENS], batch[K.TEXT_MASK]), batch[K.STATE])
    tau = torch.full((3,), 0.3)
    v1 = model.expert(torch.randn(3, CHUNK, ACTION_DIM), tau, out_a.interface, cond)
    v2 = model.expert(torch.randn(3, CHUNK, ACTION_DIM) * 5, tau, out_a.interface, cond)
    out_b = _interface(model, batch)
    assert not torch.allclose(v1, v2)
    torch.testing.assert_close(out_a.future_BND, out_b.future_BND, rtol=0, atol=0)
    for (ka, va), (kb, vb) in zip(out_a.interface, out_b.interface):
        torch.testing.assert_close(ka, kb, rtol=0, atol=0)
        torch.testing.assert_close(va, vb, rtol=0, atol=0)


def test_future_queries_reach_context_kv_at_deeper_layers():
    model = tiny_wam(depth=3)
    randomize_zero_inits(model)
    batch = tiny_batch(model)
    base = _interface(model, batch)
    with torch.no_grad():
        model.predictor.mask_token.add_(1.0)  # perturb the future-query inputs only
    pert = _interface(model, batch)
    k0, v0 = base.interface[0]
    torch.testing.assert_close(pert.interface[0][0], k0, rtol=0, atol=0)  # layer 1 sees only its own input
    torch.testing.assert_close(pert.interface[0][1], v0, rtol=0, atol=0)
    assert not torch.allclose(pert.interface[2][0], base.interface[2][0])  # bidirectional: deeper context changes
    assert not torch.allclose(pert.interface[2][1], base.interface[2][1])


def test_context_only_variant_has_no_future_tokens():
    model = tiny_wam(future_queries=False)
    batch = tiny_batch(model)
    out = _interface(model, batch)
    assert out.future_BND is None
    assert model.predictor.coords_N3.shape[0] == model.geometry.context_tokens
    losses = model.loss(batch)
    assert losses.future.item() == 0.0 and losses.action.item() > 0


def test_interface_shapes_and_future_prediction_shapes():
    model = tiny_wam()
    batch = tiny_batch(model)
    out = _interface(model, batch)
    g = model.geometry
    assert out.future_BND.shape == (3, g.future_tokens, 32)
    assert len(out.interface) == 2
    for k, v in out.interface:
        assert k.shape == v.shape == (3, 4, g.context_tokens, 16)


def test_action_loss_gradients_reach_predictor_through_interface():
    model = tiny_wam()
    randomize_zero_inits(model)
    batch = tiny_batch(model)
    model.loss(batch).action.backward()
    grads = {n: p.grad for n, p in model.predictor.named_parameters()}
    assert grads["context_proj.weight"] is not None and grads["context_proj.weight"].abs().sum() > 0
    assert grads["blocks.0.qkv.weight"].abs().sum() > 0
    assert grads["out_proj.weight"] is None or grads["out_proj.weight"].abs().sum() == 0  # only the future loss uses it


def test_cached_sampler_equals_naive_sampler():
    model = tiny_wam().double()
    randomize_zero_inits(model)
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in tiny_batch(model).items()}
    noise = torch.randn(3, CHUNK, ACTION_DIM, dtype=torch.float64)
    args = (batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])
    cached = model.predict_actions(*args, steps=10, noise_BKA=noise, cached=True)
    naive = model.predict_actions(*args, steps=10, noise_BKA=noise, cached=False)
    assert not torch.allclose(cached, noise)
    torch.testing.assert_close(cached, naive, rtol=0, atol=1e-5)
    model32 = model.float()
    c32 = model32.predict_actions(*(a.float() if a.is_floating_point() else a for a in args), noise_BKA=noise.float())
    n32 = model32.predict_actions(
        *(a.float() if a.is_floating_point() else a for a in args), noise_BKA=noise.float(), cached=False
    )
    torch.testing.assert_close(c32, n32, rtol=0, atol=1e-5)


def test_rope_scores_depend_only_on_coordinate_differences():
    torch.manual_seed(0)
    q, k = torch.randn(1, 2, 1, 64), torch.randn(1, 2, 1, 64)
    def score(pq, pk):
        rq = apply_rope_3d(q, torch.tensor([pq], dtype=torch.float32))
        rk = apply_rope_3d(k, torch.tensor([pk], dtype=torch.float32))
        return (rq * rk).sum(-1)
    s1 = score([1.0, 2.0, 3.0], [0.0, 5.0, 1.0])
    s2 = score([4.0, 9.0, 10.0], [3.0, 12.0, 8.0])  # same differences, shifted
    s3 = score([4.0, 9.0, 11.0], [3.0, 12.0, 8.0])
    torch.testing.assert_close(s1, s2, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(s1, s3, atol=1e-4)
    # channels past the three rotated slices (64 - 60) stay unrotated
    x = torch.randn(1, 1, 1, 64)
    torch.testing.assert_close(apply_rope_3d(x, torch.tensor([[3.0, 4.0, 5.0]]))[..., 60:], x[..., 60:])


def test_rope_coordinates_are_local_per_view_and_views_use_embeddings():
    coords = grid_coords(range(2), views=2, grid=(3, 3), canonical_grid=16)
    assert coords.shape == (2 * 2 * 9, 3)
    torch.testing.assert_close(coords[:9], coords[9:18])  # view 0 and view 1 share positions in tubelet 0
    assert coords[:, 1].max().item() == 15.0  # rows rescaled to the canonical 16-grid
    model = tiny_wam()
    batch = tiny_batch(model)
    ctx = batch[K.CONTEXT_LATENTS].clone()
    n_hw = 16
    ctx[:, n_hw : 2 * n_hw] = ctx[:, :n_hw]  # view 1 tokens identical to view 0 tokens
    x = model.predictor.embed_tokens(ctx)
    assert not torch.allclose(x[:, :n_hw], x[:, n_hw : 2 * n_hw])  # view embeddings tell them apart


@pytest.mark.integration
def test_overfitting_one_tiny_batch_lowers_both_losses_10x():
    torch.manual_seed(0)
    model = tiny_wam()
    batch = tiny_batch(model, b=4)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    first = model.loss(batch, generator=gen)
    a0, f0 = first.action.item(), first.future.item()
    for _ in range(400):
        loss = model.loss(batch, generator=torch.Generator().manual_seed(0))  # fixed noise and tau
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    last = model.loss(batch, generator=torch.Generator().manual_seed(0))
    assert last.action.item() < a0 / 10, (a0, last.action.item())
    assert last.future.item() < f0 / 10, (f0, last.future.item())


def test_chunk_time_padding_never_reaches_the_velocity_only_the_loss():
    """A training sample near its episode's end (rows past the end masked) gets the velocity an inference decision
    (no mask) gets: the padding would tell the model how far the demonstration's end is, which inference never
    knows.  A dimension that is invalid at every step still reaches the input (the per-dimension valid mask)."""
    model = tiny_wam().double()
    randomize_zero_inits(model)
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in tiny_batch(model).items()}
    expert = model.expert
    pred = model.predictor(batch[K.CONTEXT_LATENTS], batch[K.TEXT_TOKENS], batch[K.TEXT_MASK], batch[K.STATE])
    cond = expert.condition_kv(expert.prompt_kv(batch[K.TEXT_TOKENS], batch[K.TEXT_MASK]), batch[K.STATE])
    noisy, tau = torch.randn(3, CHUNK, ACTION_DIM, dtype=torch.float64), torch.full((3,), 0.4, dtype=torch.float64)
    padded = batch[K.ACTION_MASK]
    assert not padded[1].all()  # sample 1 ends inside its chunk
    free = expert(noisy, tau, pred.interface, cond, None)
    torch.testing.assert_close(expert(noisy, tau, pred.interface, cond, padded), free, rtol=0, atol=0)
    one_dim_off = torch.ones_like(padded)
    one_dim_off[:, :, -1] = False
    assert not torch.allclose(expert(noisy, tau, pred.interface, cond, one_dim_off), free)
    loss_padded = model.loss(batch, generator=torch.Generator().manual_seed(0)).action
    full = {**batch, K.ACTION_MASK: torch.ones_like(padded)}
    loss_full = model.loss(full, generator=torch.Generator().manual_seed(0)).action
    assert not torch.isclose(loss_padded, loss_full)  # the loss still ignores the padded rows
