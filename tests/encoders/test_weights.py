"""Official weight formats: tiny checkpoints written in each layout load back to the same outputs, and a
removed, renamed or re-shaped key is one ValueError naming the file and the key."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from tests.encoders.common import randomize, tiny_clip
from vjepa_wam.encoders import FrozenEncoder, build_encoder, encoder_entry
from vjepa_wam.encoders.dino import HFDinoEncoder
from vjepa_wam.encoders.vjepa import VJEPA2HFEncoder, official_state_dict
from vjepa_wam.encoders.wan import TINY_CONFIG, WEIGHT_FILE, WanVAEEncoder

State = dict[str, torch.Tensor]


@dataclass
class Format:
    """A tiny checkpoint in one official layout.

    make() -> (expected encoder, official state dict, write(directory, state) -> weights path);
    ``key`` is a key of the official state dict and ``shown`` how the error message names it.
    """

    encoder: str
    make: Callable[[], tuple[FrozenEncoder, State, Callable[[Path, State], Path]]]
    key: str
    shown: str


def _native(name: str) -> FrozenEncoder:
    return randomize(build_encoder(name))


def _vjepa_pt(name: str, extra: State) -> Callable:
    def make():
        enc = _native(name)
        ((ckpt_key, state),) = official_state_dict(enc).items()

        def write(d: Path, s: State) -> Path:
            torch.save({ckpt_key: {**s, **extra}, "predictor": {"x": torch.ones(2)}, "epoch": 3}, d / "enc.pt")
            return d / "enc.pt"

        return enc, state, write

    return make


def _safetensors_file(state: State, d: Path, name: str = "model.safetensors") -> Path:
    save_file({k: v.contiguous() for k, v in state.items()}, str(d / name), metadata={"format": "pt"})
    return d / name


def _timm(name: str, as_dir: bool) -> Callable:
    def make():
        enc = _native(name)

        def write(d: Path, s: State) -> Path:
            _safetensors_file(s, d)
            if as_dir:
                (d / "config.json").write_text(json.dumps({"architecture": "vit_tiny", "num_classes": 0}))
            return d if as_dir else d / "model.safetensors"

        return enc, enc.backbone.state_dict(), write

    return make


def _hf_save(model: torch.nn.Module) -> tuple[State, Callable]:
    """The on-disk state of ``save_pretrained`` (transformers may rename keys when saving), and a writer."""

    def write(d: Path, s: State) -> Path:
        model.config.save_pretrained(str(d))
        _safetensors_file(s, d)
        return d

    with tempfile.TemporaryDirectory() as staging:
        model.save_pretrained(staging)
        return load_file(str(Path(staging) / "model.safetensors")), write


def _hf_dino(name: str, config_cls: str, **config: object) -> Callable:
    def make():
        import transformers

        model = randomize(
            getattr(transformers, config_cls.replace("Config", "Model"))(getattr(transformers, config_cls)(**config))
        ).eval()
        enc = HFDinoEncoder(name, encoder_entry(name).contract, model, None)
        state, write = _hf_save(model)
        return enc, state, write

    return make


def _hf_vjepa2():
    from transformers import VJEPA2Config, VJEPA2Model

    cfg = VJEPA2Config(
        hidden_size=64, num_attention_heads=2, num_hidden_layers=2, patch_size=8, crop_size=64, frames_per_clip=16,
        pred_hidden_size=32, pred_num_attention_heads=2, pred_num_hidden_layers=1,
    )  # fmt: skip
    model = randomize(VJEPA2Model(cfg)).eval()
    enc = VJEPA2HFEncoder("vjepa2_tiny", encoder_entry("vjepa2_tiny").contract, model.encoder, None)
    state, write = _hf_save(model)
    return enc, state, write


def _wan(pipeline_root: bool) -> Callable:
    def make():
        from diffusers import AutoencoderKLWan

        vae = randomize(AutoencoderKLWan(**TINY_CONFIG), scale=0.02)
        state = {k: v.clone() for k, v in vae.state_dict().items()}
        config = dict(vae.config)
        enc = WanVAEEncoder("wan2_2_vae_tiny", encoder_entry("wan2_2_vae_tiny").contract, vae, None)

        def write(d: Path, s: State) -> Path:
            vae_dir = d / "vae" if pipeline_root else d
            vae_dir.mkdir(exist_ok=True)
            AutoencoderKLWan.from_config(config).save_config(str(vae_dir))
            _safetensors_file(s, vae_dir, WEIGHT_FILE)
            return d

        return enc, state, write

    return make


IV3_OTHERS = {
    "model.visual.merger.linear_fc1.weight": torch.ones(4, 4),
    "model.visual.deepstack_merger_list.0.norm.weight": torch.ones(4),
    "model.language_model.embed_tokens.weight": torch.ones(8, 4),
    "lm_head.weight": torch.ones(8, 4),
}


def _internvideo3(sharded: bool) -> Callable:
    def make():
        enc = _native("internvideo3_tiny")
        state = {"model.visual." + k: v for k, v in enc.tower.state_dict().items()}

        def write(d: Path, s: State) -> Path:
            full = {**s, **IV3_OTHERS}
            if not sharded:
                return _safetensors_file(full, d, "iv3.safetensors")
            keys = sorted(full)
            shards = {"model-00001-of-00002.safetensors": keys[::2], "model-00002-of-00002.safetensors": keys[1::2]}
            for shard, names in shards.items():
                _safetensors_file({k: full[k] for k in names}, d, shard)
            weight_map = {k: shard for shard, names in shards.items() for k in names}
            (d / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
            return d

        return enc, state, write

    return make


def _internvideo2():
    enc = _native("internvideo2_tiny")
    head = {
        "clip_projector.norm1_q.weight": torch.ones(48),
        "fc_norm.weight": torch.ones(8),
        "head.weight": torch.ones(3, 8),
    }

    def write(d: Path, s: State) -> Path:
        torch.save({"model": {**s, **head}, "epoch": 1}, d / "iv2.pth")
        return d / "iv2.pth"

    return enc, dict(enc.vit.state_dict()), write


FORMATS = {
    "vjepa2_1.pt": Format("vjepa2_1_tiny", _vjepa_pt("vjepa2_1_tiny", {}),
                          "module.backbone.blocks.0.attn.qkv.weight", "blocks.0.attn.qkv.weight"),
    "vjepa2.pt": Format("vjepa2_tiny", _vjepa_pt("vjepa2_tiny", {"module.backbone.pos_embed": torch.zeros(1, 4, 64)}),
                        "module.backbone.norm.weight", "norm.weight"),
    "vjepa2.hf": Format("vjepa2_tiny", _hf_vjepa2, "encoder.layer.1.mlp.fc1.weight", "encoder.layer.1.mlp.fc1.weight"),
    "dinov2.timm": Format("dinov2_tiny", _timm("dinov2_tiny", False), "blocks.0.attn.qkv.weight",
                          "blocks.0.attn.qkv.weight"),
    "dinov2.timm_dir": Format("dinov2_tiny", _timm("dinov2_tiny", True), "pos_embed", "pos_embed"),
    "dinov2.hf": Format("dinov2_tiny", _hf_dino("dinov2_tiny", "Dinov2Config", hidden_size=32, num_hidden_layers=2,
                                                num_attention_heads=2, patch_size=8, image_size=64),
                        "encoder.layer.0.norm1.weight", "encoder.layer.0.norm1.weight"),
    "dinov3.timm": Format("dinov3_tiny", _timm("dinov3_tiny", False), "reg_token", "reg_token"),
    "dinov3.hf": Format("dinov3_tiny", _hf_dino("dinov3_tiny", "DINOv3ViTConfig", hidden_size=32, intermediate_size=128,
                                                num_hidden_layers=2, num_attention_heads=2, patch_size=8,
                                                image_size=64, num_register_tokens=4),
                        "embeddings.register_tokens", "embeddings.register_tokens"),
    "wan.diffusers": Format("wan2_2_vae_tiny", _wan(False), "encoder.conv_in.weight", "encoder.conv_in.weight"),
    "wan.pipeline": Format("wan2_2_vae_tiny", _wan(True), "decoder.conv_out.weight", "decoder.conv_out.weight"),
    "internvideo3.file": Format("internvideo3_tiny", _internvideo3(False), "model.visual.pos_embed.weight",
                                "pos_embed.weight"),
    "internvideo3.sharded": Format("internvideo3_tiny", _internvideo3(True),
                                   "model.visual.blocks.1.mlp.linear_fc2.bias", "blocks.1.mlp.linear_fc2.bias"),
    "internvideo2.pth": Format("internvideo2_tiny", _internvideo2, "blocks.0.attn.q_norm.weight",
                               "blocks.0.attn.q_norm.weight"),
}  # fmt: skip


@pytest.fixture(scope="module")
def clip() -> torch.Tensor:
    return tiny_clip(1, 2, 6)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_round_trip_in_the_official_layout(tmp_path, clip, fmt):
    spec = FORMATS[fmt]
    expected, state, write = spec.make()
    loaded = build_encoder(spec.encoder, weights=str(write(tmp_path, state)))
    assert type(loaded) is type(expected) and loaded.weights is not None
    torch.testing.assert_close(loaded.encode_targets(clip, 1), expected.encode_targets(clip, 1), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(loaded.encode_context(clip, 1), expected.encode_context(clip, 1), atol=1e-5, rtol=1e-4)
    seeded = build_encoder(spec.encoder)  # the loaded weights are not the seeded init
    assert not torch.allclose(seeded.encode_context(clip, 1).float(), loaded.encode_context(clip, 1), atol=1e-3)


def _corrupt(state: State, key: str, op: str) -> State:
    state = dict(state)
    if op == "removed":
        del state[key]
    elif op == "renamed":
        state[key.replace(key.rsplit(".", 1)[-1], "renamed_" + key.rsplit(".", 1)[-1])] = state.pop(key)
    else:
        state[key] = torch.cat([state[key], state[key][:1]])  # one extra row: mis-shaped
    return state


@pytest.mark.parametrize("op", ["removed", "renamed", "reshaped"])
@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_corrupted_checkpoint_names_the_file_and_the_key(tmp_path, fmt, op):
    spec = FORMATS[fmt]
    _, state, write = spec.make()
    assert spec.key in state, sorted(state)[:10]
    path = write(tmp_path, _corrupt(state, spec.key, op))
    with pytest.raises(ValueError) as err:
        build_encoder(spec.encoder, weights=str(path))
    message = str(err.value)
    assert spec.shown in message and path.name in message, message
    assert ("mis-shaped" if op == "reshaped" else "missing") in message


def test_container_key_and_config_mismatches_are_reported(tmp_path):
    enc = _native("vjepa2_1_tiny")
    torch.save({"target_encoder": official_state_dict(enc)["ema_encoder"]}, tmp_path / "wrong_key.pt")
    with pytest.raises(ValueError, match="no 'ema_encoder' entry"):
        build_encoder("vjepa2_1_tiny", weights=str(tmp_path / "wrong_key.pt"))
    _, state, write = FORMATS["dinov3.hf"].make()
    with pytest.raises(ValueError, match="model_type 'dinov3_vit'"):
        build_encoder("dinov2_tiny", weights=str(write(tmp_path, state)))
