"""The paper's two calls on every tiny family: shapes, grid alignment, causality, LayerNorm, views, frozen."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import pytest
import torch

from tests.encoders.common import FRAMES, TINY, tiny_clip
from vjepa_wam.encoders import build_encoder

TUBELETS = FRAMES // 2


@pytest.fixture(scope="module")
def encoders() -> dict:
    return {name: build_encoder(name) for name in TINY}


@pytest.fixture(scope="module")
def clip() -> torch.Tensor:
    return tiny_clip()


def test_all_tiny_families_share_the_grid_and_token_counts(encoders, clip):
    b, v = clip.shape[:2]
    counts = set()
    for name, enc in encoders.items():
        hw = enc.contract.grid[0] * enc.contract.grid[1]
        ctx, tgt = enc.encode_context(clip, 1), enc.encode_targets(clip, 1)
        assert ctx.shape == (b, v * hw, enc.contract.dim), name
        assert tgt.shape == (b, (TUBELETS - 1) * v * hw, enc.contract.dim), name
        assert ctx.dtype == tgt.dtype == torch.float32
        counts.add((enc.contract.grid, ctx.shape[1], tgt.shape[1]))
    assert counts == {((8, 8), 128, 512)}


@pytest.mark.parametrize("name", TINY)
def test_future_pixels_never_reach_context_but_change_targets(encoders, clip, name):
    enc = encoders[name]
    future = clip.clone()
    future[:, :, 2:] = 255 - future[:, :, 2:]
    torch.testing.assert_close(enc.encode_context(future, 1), enc.encode_context(clip, 1), rtol=0, atol=0)
    assert not torch.allclose(enc.encode_targets(future, 1), enc.encode_targets(clip, 1), atol=1e-4)
    current = clip.clone()
    current[:, :, 1] = 255 - current[:, :, 1]  # the observed frame t (fed by every family)
    assert not torch.allclose(enc.encode_context(current, 1), enc.encode_context(clip, 1), atol=1e-4)


@pytest.mark.parametrize("name", TINY)
def test_two_context_tubelets_keep_the_third_tubelet_out(encoders, clip, name):
    enc = encoders[name]
    hw, v = enc.contract.grid[0] * enc.contract.grid[1], clip.shape[1]
    ctx = enc.encode_context(clip, context_tubelets=2)
    assert ctx.shape[1] == 2 * v * hw and enc.encode_targets(clip, context_tubelets=2).shape[1] == 3 * v * hw
    later = clip.clone()
    later[:, :, 4:] = 0
    torch.testing.assert_close(enc.encode_context(later, context_tubelets=2), ctx, rtol=0, atol=0)


@pytest.mark.parametrize("name", TINY)
def test_targets_are_layer_normed_per_token(encoders, clip, name):
    tgt = encoders[name].encode_targets(clip, 1)
    torch.testing.assert_close(tgt.mean(-1), torch.zeros(tgt.shape[:2]), atol=1e-4, rtol=0)
    torch.testing.assert_close(tgt.var(-1, unbiased=False), torch.ones(tgt.shape[:2]), atol=2e-2, rtol=0)


@pytest.mark.parametrize("name", TINY)
def test_views_are_encoded_independently_in_tubelet_view_row_column_order(encoders, clip, name):
    enc = encoders[name]
    hw = enc.contract.grid[0] * enc.contract.grid[1]
    both = enc.encode_targets(clip, 1).unflatten(1, (TUBELETS - 1, 2, hw))  # (B, P, V, hw, D)
    for view in range(2):
        alone = enc.encode_targets(clip[:, view : view + 1], 1).unflatten(1, (TUBELETS - 1, 1, hw))
        torch.testing.assert_close(both[:, :, view], alone[:, :, 0], atol=1e-5, rtol=1e-4)
    ctx = enc.encode_context(clip, 1).unflatten(1, (2, hw))
    swapped = enc.encode_context(clip.flip(1), 1).unflatten(1, (2, hw))
    torch.testing.assert_close(swapped.flip(1), ctx, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name", TINY)
def test_frozen_and_any_input_resolution(encoders, name):
    enc = encoders[name]
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.training and not any(m.training for m in enc.modules())
    small, large = tiny_clip(1, 1, 4, side=40), tiny_clip(1, 1, 4, side=96)
    out_small, out_large = enc.encode_targets(small, 1), enc.encode_targets(large, 1)
    assert out_small.shape == out_large.shape and out_small.grad_fn is None
    with pytest.raises(ValueError, match="multiple of the tubelet size"):
        enc.encode_context(tiny_clip(1, 1, 5), 1)


def test_preprocess_applies_the_contract(encoders):
    enc = encoders["dinov2_tiny"]  # (1,): the later frame of each pair, ImageNet normalization
    clip = torch.zeros(1, 1, 4, 3, 64, 64, dtype=torch.uint8)
    clip[:, :, 1] = 255
    x = enc.preprocess(clip)  # (BV, C, T', R, R)
    assert x.shape == (1, 3, 2, 64, 64)
    mean, std = torch.tensor(enc.contract.mean), torch.tensor(enc.contract.std)
    torch.testing.assert_close(x[0, :, 0, 0, 0], (1 - mean) / std)
    torch.testing.assert_close(x[0, :, 1, 0, 0], -mean / std)


def _state_digest(names: tuple[str, ...]) -> dict[str, str]:
    """Per encoder and tensor (``name/key``) a SHA-1 of its float32 bytes, so a mismatch names the tensor."""
    digests = {}
    for name in names:
        for key, t in sorted(build_encoder(name).state_dict().items()):
            digests[f"{name}/{key}"] = hashlib.sha1(t.detach().float().contiguous().numpy().tobytes()).hexdigest()
    return digests


@pytest.mark.integration
def test_tiny_weights_are_identical_across_processes():
    names = [*TINY, "vjepa2_1_tiny_p16"]  # the demo's encoder too: make demo's determinism rests on it
    code = (
        f"import json; from tests.encoders.test_calls import _state_digest; print(json.dumps(_state_digest({names!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    theirs, ours = json.loads(out.strip().splitlines()[-1]), _state_digest(names)
    assert theirs.keys() == ours.keys()
    assert [k for k in ours if theirs[k] != ours[k]] == []


def test_the_16_px_patch_variant_gives_a_4_by_4_grid(clip):
    enc = build_encoder("vjepa2_1_tiny_p16")
    assert enc.contract.grid == (4, 4) and enc.contract.dim == 64
    context, targets = enc.encode_context(clip, 1), enc.encode_targets(clip, 1)
    tubelets = FRAMES // enc.contract.tubelet_size
    assert context.shape == (clip.shape[0], clip.shape[1] * 16, 64)
    assert targets.shape == (clip.shape[0], clip.shape[1] * 16 * (tubelets - 1), 64)
