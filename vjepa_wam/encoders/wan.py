"""WAN2.2 VAE as a frozen encoder (the reconstructive foundation of Table 4).

What is run: the diffusers ``AutoencoderKLWan`` encoder and ``quant_conv`` (about 150M parameters for
the Wan2.2 TI2V-5B VAE, the paper's count); the decoder of the released file is loaded strictly, then
dropped.  Output: the posterior mean, normalized per channel with the config's ``latents_mean`` /
``latents_std`` (48-d tokens; patchify 2 x three 2x downsamples = 16x spatial compression, so 224 px
gives the 14x14 grid).

Temporal alignment (paper appendix "Input alignment"): temporal stride 2 on the input frames, i.e. the
later frame of each pair (``frames_per_tubelet=(1,)``), and every kept frame is encoded on its own (the
causal VAE's first-frame path), giving one temporal position per tubelet: a 10-frame clip gives 5, as
for the other families.  Future pixels therefore never reach the context latents.

Weights: a diffusers directory (``config.json`` + ``diffusion_pytorch_model.safetensors``), either the
VAE folder itself or a pipeline root with a ``vae/`` sub-folder (``Wan-AI/Wan2.2-TI2V-5B-Diffusers``).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from vjepa_wam.encoders import checkpoints as ckpt
from vjepa_wam.encoders.base import FrozenEncoder, PreprocessContract, TubeletEncoder
from vjepa_wam.encoders.registry import Builder, EncoderEntry, register_encoder, unknown_options

# Wan-AI/Wan2.2-TI2V-5B-Diffusers vae/config.json (architecture and latent statistics).
WAN22_LATENTS_MEAN = (
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813, 0.0891,
    0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313, -0.1649, 0.0117, 0.0723,
    -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
)  # fmt: skip
WAN22_LATENTS_STD = (
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
)  # fmt: skip
WAN22_CONFIG = {
    "base_dim": 160, "decoder_base_dim": 256, "z_dim": 48, "dim_mult": [1, 2, 4, 4], "num_res_blocks": 2,
    "attn_scales": [], "temperal_downsample": [False, True, True], "dropout": 0.0, "is_residual": True,
    "in_channels": 12, "out_channels": 12, "patch_size": 2, "scale_factor_temporal": 4,
    "scale_factor_spatial": 16, "latents_mean": list(WAN22_LATENTS_MEAN), "latents_std": list(WAN22_LATENTS_STD),
}  # fmt: skip
TINY_CONFIG = {
    **WAN22_CONFIG, "base_dim": 8, "decoder_base_dim": 8, "z_dim": 16, "dim_mult": [1, 2, 2], "num_res_blocks": 1,
    "temperal_downsample": [False, True], "scale_factor_spatial": 8,
    "latents_mean": [0.1 * (i % 5 - 2) for i in range(16)], "latents_std": [1.0 + 0.1 * (i % 3) for i in range(16)],
}  # fmt: skip
WEIGHT_FILE = "diffusion_pytorch_model.safetensors"
CONFIGS = {"wan2_2_vae": WAN22_CONFIG, "wan2_2_vae_tiny": TINY_CONFIG}  # also what encoder pretraining builds


class WanVAEEncoder(TubeletEncoder):
    """Per-frame WAN VAE posterior mean, per-channel normalized: (N, z, 1, h, w) -> (N, h*w, z)."""

    def __init__(self, name: str, contract: PreprocessContract, vae: nn.Module, weights: str | None = None) -> None:
        super().__init__(name, contract, weights)
        z = vae.config.z_dim
        if z != contract.dim:
            raise ValueError(f"WAN VAE config has z_dim {z}, but encoder {name!r} expects {contract.dim}")
        vae.decoder, vae.post_quant_conv = None, None  # never run: only the encoder path is kept
        self.vae = vae
        self.register_buffer("latents_mean", torch.tensor(vae.config.latents_mean).view(1, z, 1, 1, 1), False)
        self.register_buffer("latents_std", torch.tensor(vae.config.latents_std).view(1, z, 1, 1, 1), False)

    def encode_tubelets(self, pixels_NCFHW: torch.Tensor) -> torch.Tensor:
        mean = self.vae.encode(pixels_NCFHW).latent_dist.mean  # one frame -> one latent frame
        latents = (mean - self.latents_mean) / self.latents_std
        return latents.flatten(2).transpose(1, 2)


def _vae_dir(path: Path) -> Path:
    if (path / "vae" / "config.json").is_file():
        return path / "vae"
    if not ckpt.is_hf_dir(path, "_class_name"):
        raise FileNotFoundError(
            f"{path}: expected a diffusers AutoencoderKLWan directory (config.json + {WEIGHT_FILE})"
        )
    return path


def _builder(config: dict) -> Builder:
    def build(name: str, contract: PreprocessContract, weights: str | None, **options: object) -> FrozenEncoder:
        from diffusers import AutoencoderKLWan

        unknown_options(name, options)
        if weights is None:
            return WanVAEEncoder(name, contract, AutoencoderKLWan(**config), weights)
        path = _vae_dir(ckpt.resolve_weights(weights))
        vae = AutoencoderKLWan.from_config(AutoencoderKLWan.load_config(str(path)))
        ckpt.load_strict(vae, ckpt.read_safetensors(path), path)
        return WanVAEEncoder(name, contract, vae, weights)

    return build


FMT = "diffusers AutoencoderKLWan dir (config.json + {file}) or pipeline root with vae/ ({hub})"
_MEAN, _STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)  # pixels in [-1, 1]
register_encoder(
    EncoderEntry(
        "wan2_2_vae", "wan2_2_vae", PreprocessContract(224, _MEAN, _STD, 16, 2, (1,), 48),
        _builder(CONFIGS["wan2_2_vae"]), FMT.format(file=WEIGHT_FILE, hub="Wan-AI/Wan2.2-TI2V-5B-Diffusers"),
        "WAN2.2 VAE encoder (posterior mean, normalized), temporal stride 2",
    )
)  # fmt: skip
register_encoder(
    EncoderEntry(
        "wan2_2_vae_tiny", "wan2_2_vae", PreprocessContract(64, _MEAN, _STD, 8, 2, (1,), 16),
        _builder(CONFIGS["wan2_2_vae_tiny"]), FMT.format(file=WEIGHT_FILE, hub="tests"),
        "tiny random WAN2.2-style VAE (tests)", tiny=True,
    )
)  # fmt: skip
