"""WAN-like VAE pretraining: a causal video VAE trained to reconstruct clips through a temporally compressed latent.

The whole ``AutoencoderKLWan`` of the registry entry's config (``vjepa_wam.encoders.wan.CONFIGS``; encoder and
decoder, built under the registry's seed, so the encoder starts as the random twin) encodes a clip of
``1 + 2k`` frames into ``1 + k`` latent frames (the tiny config compresses time by 2: its causal first frame alone,
then pairs), samples the posterior and decodes it.  Loss: L1 + MSE reconstruction of the clip in [-1, 1] plus
``kl_weight`` times the KL divergence to the unit Gaussian (both per element).  The frozen encoder the registry
serves encodes each kept frame on its own, the causal VAE's first-frame path, which every training clip exercises.

Its per-channel normalization (``latents_mean`` / ``latents_std``, as in WAN's config) is measured during training:
an EMA (``stats_momentum``) of the channel mean and std of the posterior means of the clips' first frames.  The
exported encoder carries them as buffers; ``vjepa_wam.encoders.pretrained`` ships them with its weights.
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from vjepa_wam.encoders.base import FrozenEncoder
from experiments.pretraining.base import PretrainObjective
from vjepa_wam.encoders.registry import BUILD_SEED
from vjepa_wam.encoders.wan import CONFIGS, WanVAEEncoder


class VAEObjective(PretrainObjective):
    """Reconstruction + KL training of a WAN-style causal VAE.

    Args:
        encoder: registry name (``wan2_2_vae_tiny``).
        kl_weight: weight of the KL term.
        mse_weight: weight of the MSE term beside the L1 one.
        stats_momentum: EMA momentum of the latent channel statistics.
    """

    def __init__(
        self,
        encoder: str = "wan2_2_vae_tiny",
        kl_weight: float = 1e-3,
        mse_weight: float = 1.0,
        stats_momentum: float = 0.98,
    ) -> None:
        super().__init__(encoder)
        if encoder not in CONFIGS:
            raise ValueError(f"the vae objective trains WAN VAEs {sorted(CONFIGS)}; got {encoder!r}")
        from diffusers import AutoencoderKLWan

        self.config = CONFIGS[encoder]
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(BUILD_SEED)  # the registry's init: the encoder starts as the random twin
            self.vae = AutoencoderKLWan(**self.config)
        z = self.config["z_dim"]
        self.register_buffer("latents_mean", torch.zeros(z))
        self.register_buffer("latents_std", torch.ones(z))
        self.register_buffer("stats_seen", torch.zeros((), dtype=torch.bool))
        self.kl_weight, self.mse_weight, self.stats_momentum = kl_weight, mse_weight, stats_momentum

    def loss(self, batch: dict[str, Any], progress: float) -> dict[str, torch.Tensor]:
        video = batch["video"]  # (B, T, C, H, W) uint8, T = 1 + 2k
        mean = torch.tensor(self.contract.mean).view(1, 3, 1, 1, 1)
        std = torch.tensor(self.contract.std).view(1, 3, 1, 1, 1)
        x = (video.float().div(255.0).transpose(1, 2) - mean) / std  # (B, C, T, H, W) in [-1, 1]
        posterior = self.vae.encode(x).latent_dist
        recon = self.vae.decode(posterior.sample()).sample
        losses = {
            "loss_l1": (recon - x).abs().mean(),
            "loss_mse": (recon - x).pow(2).mean(),
            "loss_kl": 0.5 * (posterior.mean.pow(2) + posterior.var - 1.0 - posterior.logvar).mean(),
        }
        losses["loss"] = losses["loss_l1"] + self.mse_weight * losses["loss_mse"] + self.kl_weight * losses["loss_kl"]
        self._track(posterior.mean[:, :, 0].detach())
        return losses

    @torch.no_grad()
    def _track(self, first_BZhw: torch.Tensor) -> None:
        channels = first_BZhw.transpose(0, 1).flatten(1)  # (Z, B*h*w)
        momentum = self.stats_momentum if bool(self.stats_seen) else 0.0
        self.latents_mean.lerp_(channels.mean(1), 1 - momentum)
        self.latents_std.lerp_(channels.std(1).clamp_min(1e-3), 1 - momentum)
        self.stats_seen.fill_(True)

    def export(self) -> FrozenEncoder:
        vae = copy.deepcopy(self.vae)
        z = self.config["z_dim"]
        vae.register_to_config(latents_mean=self.latents_mean.tolist(), latents_std=self.latents_std.tolist())
        encoder = WanVAEEncoder(self.encoder_name, self.contract, vae)
        encoder.latents_mean.copy_(self.latents_mean.view(1, z, 1, 1, 1))
        encoder.latents_std.copy_(self.latents_std.view(1, z, 1, 1, 1))
        return encoder.freeze()
