"""Family semantics against independent references: transformers' V-JEPA 2, the official position
formulas of V-JEPA 2 / 2.1 and InternVideo3, the DINO backbones and the WAN VAE posterior."""

from __future__ import annotations

import pytest
import torch

from tests.encoders.common import randomize, tiny_clip
from vjepa_wam.encoders import build_encoder, encoder_entry
from vjepa_wam.encoders.internvideo import rotate_half
from vjepa_wam.encoders.vjepa import VJEPA2HFEncoder
from vjepa_wam.nn.rope import apply_rope_3d, grid_coords


def _to_hf_keys(native: dict[str, torch.Tensor], dim: int) -> dict[str, torch.Tensor]:
    """V-JEPA 2 native names -> transformers ``VJEPA2Encoder`` names (qkv split into query/key/value)."""
    out = {}
    for k, v in native.items():
        k = k.replace("patch_embed.", "embeddings.patch_embeddings.").replace("blocks.", "layer.")
        k = "layernorm." + k[5:] if k.startswith("norm.") else k.replace(".attn.", ".attention.")
        if ".qkv." in k:
            for part, chunk in zip(("query", "key", "value"), v.split(dim)):
                out[k.replace("qkv", part)] = chunk
        else:
            out[k] = v
    return out


@pytest.fixture(scope="module")
def hf_pair():
    from transformers import VJEPA2Config
    from transformers.models.vjepa2.modeling_vjepa2 import VJEPA2Encoder

    native = randomize(build_encoder("vjepa2_tiny"))
    cfg = VJEPA2Config(hidden_size=64, num_attention_heads=2, num_hidden_layers=2, patch_size=8, crop_size=64)
    hf_encoder = VJEPA2Encoder(cfg).eval()
    hf_encoder.load_state_dict(_to_hf_keys(native.vit.state_dict(), 64), strict=True)
    return native, VJEPA2HFEncoder("vjepa2_tiny", native.contract, hf_encoder)


def test_vjepa2_native_matches_transformers_on_converted_weights(hf_pair):
    native, hf = hf_pair
    clip = tiny_clip(2, 2, 10)
    torch.testing.assert_close(native.encode_targets(clip, 1), hf.encode_targets(clip, 1), atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(native.encode_context(clip, 1), hf.encode_context(clip, 1), atol=2e-5, rtol=1e-4)


def test_vjepa2_hf_layers_match_the_full_transformers_encoder(hf_pair):
    _, hf = hf_pair
    pixels = hf.preprocess(tiny_clip(1, 2, 6))  # (BV, C, T, R, R)
    ours = hf.blocks_forward(hf.embed(pixels), range(3))
    torch.testing.assert_close(ours, hf.hf(pixels.transpose(1, 2)).last_hidden_state, atol=1e-5, rtol=1e-4)


def _official_positions(tubelets: int, grid: int, pretrained_grid: int | None) -> torch.Tensor:
    """Token ids -> (tubelet, row, column) as the official RoPE attention decomposes them."""
    ids = torch.arange(tubelets * grid * grid)
    frame = ids // (grid * grid)
    row = (ids - frame * grid * grid) // grid
    col = ids - frame * grid * grid - row * grid
    if pretrained_grid is not None:  # V-JEPA 2.1 interpolate_rope
        row, col = row * (pretrained_grid - 1) / (grid - 1), col * (pretrained_grid - 1) / (grid - 1)
    return torch.stack([frame.float(), row.float(), col.float()], dim=-1)


def _official_rotate(x: torch.Tensor, pos: torch.Tensor, interleaved: bool) -> torch.Tensor:
    d = x.shape[-1]
    omega = 1.0 / 10000 ** (torch.arange(d // 2, dtype=torch.float32) / (d / 2.0))
    freq = pos[:, None] * omega
    expand = (lambda t: t.repeat_interleave(2, -1)) if interleaved else (lambda t: t.repeat(1, 2))
    y = torch.stack((-x[..., 1::2], x[..., 0::2]), dim=-1).flatten(-2)
    return x * expand(freq.cos()) + y * expand(freq.sin())


@pytest.mark.parametrize("name", ["vjepa2_1_tiny", "vjepa2_tiny"])
def test_vjepa_rope_matches_the_official_id_decomposition_and_pairing(name):
    enc = build_encoder(name)
    arch, grid = enc.vit.arch, enc.contract.grid[0]
    coords = grid_coords(range(3), 1, enc.contract.grid, arch.canonical_grid)
    official = _official_positions(3, grid, 16 if arch.pairing == "interleaved" else None)
    torch.testing.assert_close(coords, official)
    q = torch.randn(1, 2, coords.shape[0], 32)
    s = 2 * ((32 // 3) // 2)
    ref = torch.cat(
        [_official_rotate(q[..., i * s : (i + 1) * s], official[:, i], arch.pairing == "interleaved") for i in range(3)]
        + [q[..., 3 * s :]],
        dim=-1,
    )
    torch.testing.assert_close(apply_rope_3d(q, coords, arch.pairing), ref, atol=1e-5, rtol=1e-5)


def test_internvideo3_matches_the_official_merge_order_positions():
    enc = randomize(build_encoder("internvideo3_tiny"))
    tower, (h, w), merge = enc.tower, enc.contract.grid, 2
    pixels = enc.preprocess(tiny_clip(1, 1, 2))  # one tubelet: (1, C, 2, R, R)
    # official token order: (block row, block col, intra row, intra col) with merge size 2
    br, bc, ir, ic = torch.meshgrid(*(torch.arange(n) for n in (h // merge, w // merge, merge, merge)), indexing="ij")
    rows, cols = (br * merge + ir).flatten(), (bc * merge + ic).flatten()
    perm = rows * w + cols
    # official fast_pos_embed_interpolate: floor/ceil bilinear over linspace(0, g - 1, n)
    g = tower.arch.pos_grid
    hi, wi = torch.linspace(0, g - 1, h), torch.linspace(0, g - 1, w)
    hf, wf = hi.int(), wi.int()
    hc, wc = (hf + 1).clip(max=g - 1), (wf + 1).clip(max=g - 1)
    dh, dw = (hi - hf)[:, None], (wi - wf)[None]
    table = tower.pos_embed.weight
    pos = sum(
        table[(a[:, None] * g + b[None]).flatten()] * wgt.flatten()[:, None]
        for a, b, wgt in (
            (hf, wf, (1 - dh) * (1 - dw)),
            (hf, wc, (1 - dh) * dw),
            (hc, wf, dh * (1 - dw)),
            (hc, wc, dh * dw),
        )
    )[perm]
    # official rot_pos_emb: freq_table[(row, col)] flattened, then cat(emb, emb); rotate-half pairing
    head_dim = tower.arch.dim // tower.arch.heads
    inv = 1.0 / 10000 ** (torch.arange(0, head_dim // 2, 2, dtype=torch.float32) / (head_dim // 2))
    emb = torch.cat([rows[:, None] * inv, cols[:, None] * inv], dim=-1)
    emb = torch.cat([emb, emb], dim=-1)
    x = tower.patch_embed(pixels)[:, perm] + pos
    for blk in tower.blocks:
        x = blk(x, (emb.cos(), emb.sin()))
    torch.testing.assert_close(tower(pixels)[:, perm], x, atol=1e-5, rtol=1e-4)
    q = torch.randn(5, head_dim)
    torch.testing.assert_close(rotate_half(rotate_half(q)), -q)  # rotate-half is a quarter turn


@pytest.mark.parametrize("name", ["dinov2_tiny", "dinov3_tiny"])
def test_dino_context_is_the_backbone_on_the_later_frame_without_prefix_tokens(name):
    enc = randomize(build_encoder(name))
    clip = tiny_clip(1, 1, 4)
    frame = enc.preprocess(clip)[:, :, 0]  # later frame of tubelet 0
    ref = enc.backbone.forward_features(frame)[:, enc.contract.prefix_tokens :]
    assert enc.backbone.num_prefix_tokens == encoder_entry(name).contract.prefix_tokens
    torch.testing.assert_close(enc.encode_context(clip, 1), ref, atol=1e-5, rtol=1e-4)


def test_wan_context_is_the_normalized_posterior_mean_of_the_later_frame():
    enc = build_encoder("wan2_2_vae_tiny")
    clip = tiny_clip(1, 1, 4)
    frame = enc.preprocess(clip)[:, :, :1]  # (1, C, 1, R, R): the later frame of tubelet 0
    mean = enc.vae.encode(frame).latent_dist.mean
    z = mean.shape[1]
    cfg = enc.vae.config
    ref = (mean - torch.tensor(cfg.latents_mean).view(1, z, 1, 1, 1)) / torch.tensor(cfg.latents_std).view(
        1, z, 1, 1, 1
    )
    torch.testing.assert_close(enc.encode_context(clip, 1), ref.flatten(2).transpose(1, 2), atol=1e-5, rtol=1e-4)
    assert enc.vae.decoder is None  # only the encoder path is kept (and counted)


def test_internvideo2_positions_cover_at_most_the_pretrained_frames():
    enc = build_encoder("internvideo2_tiny")
    assert enc.encode_targets(tiny_clip(1, 1, 16), 1).shape[1] == 7 * 64  # 8 tubelets = 8 position frames
    with pytest.raises(ValueError, match="positions for 8 frames"):
        enc.encode_targets(tiny_clip(1, 1, 18), 1)
