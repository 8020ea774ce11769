"""The policy of a trained model: requests (:class:`vjepa_wam.policy.request.PolicyRequest`) -> one batched
imagine-then-act pass.

``WAMPolicy.act(requests)`` stacks the [past, current] frames of every view of every pending request into one
uint8 clip (B, V, 2, C, H, W), preprocesses it for the frozen encoder and runs the inference core
(:class:`vjepa_wam.models.inference.FastPolicyCore`: the encoder's context pass, the predictor once, the expert's
Euler steps), and returns denormalized action chunks.  Each distinct instruction is embedded once and its text K/V
cached (the ``prompt_cache`` most recently used ones: a server seeing many prompts stays bounded).  The policy is
built from plain parts (model, encoders, normalizer, views): from a LightningModule, a checkpoint (read without
the LightningModule) or an exported folder.
The flow-matching noise of each chunk is the request's own (``PolicyRequest.noise``) or comes from its episode's
generator (:class:`EpisodeNoise`, :meth:`WAMPolicy.noise_for`: the one place noise is drawn, in process and in the
server), so an evaluation is reproducible: the same checkpoint, seed and episodes give the same rollouts whatever
the number of simulator workers and however their requests were batched.  A request that carries the running plan
(``PolicyRequest.prefix``, the ``rtc`` execution mode) gets its chunk by real-time chunking (``vjepa_wam.control.rtc``)
over the same cached context and velocity.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vjepa_wam.control.config import ActionPrefix
from vjepa_wam.data.normalization import Normalizer
from vjepa_wam.encoders.base import FrozenEncoder
from vjepa_wam.models.inference import FastPolicyCore, InferenceOptions, Prompt
from vjepa_wam.models.wam import WorldActionModel
from vjepa_wam.policy.policy_config import PolicyConfig, read_checkpoint
from vjepa_wam.policy.request import PolicyRequest


class EpisodeNoise:
    """Flow-matching start noise drawn per episode: one generator per ``episode_id``, seeded from ``seed`` and the
    id (CRC-32, the same in every process), so an episode's k-th chunk gets the same noise in any batch.

    Args:
        seed: the evaluation's noise seed (another seed re-rolls the policy noise of every episode).
        shape: the noise of one chunk, (K, A).
        keep: most episodes whose generator is kept, least recently drawn dropped first (a long-running server
            sees episodes without end; an evaluation has far fewer running at once, and a dropped episode that is
            run again restarts its generator anyway).
    """

    def __init__(self, seed: int, shape: tuple[int, int], keep: int = 4096) -> None:
        if keep < 1:
            raise ValueError(f"EpisodeNoise.keep must be >= 1, got {keep}")
        self.seed, self.shape, self.keep = int(seed), tuple(shape), keep
        self._generators: OrderedDict[str, torch.Generator] = OrderedDict()

    def episode_seed(self, episode_id: str) -> int:
        return zlib.crc32(f"{self.seed}:{episode_id}".encode())

    def draw(self, episode_ids: Sequence[str], restart: Sequence[bool] | None = None) -> torch.Tensor:
        """(B, K, A) noise, row b from episode ``episode_ids[b]``'s generator; ``restart[b]`` (the first request of
        an attempt at the episode) re-seeds it first, so a retried episode draws what a clean run draws."""
        rows = []
        for b, episode_id in enumerate(episode_ids):
            generator = self._generators.get(episode_id)
            if generator is None or (restart is not None and restart[b]):
                generator = self._generators[episode_id] = torch.Generator().manual_seed(self.episode_seed(episode_id))
            self._generators.move_to_end(episode_id)
            rows.append(torch.randn(self.shape, generator=generator))
        while len(self._generators) > self.keep:
            self._generators.popitem(last=False)
        return torch.stack(rows)


class WAMPolicy:
    """Implements the ``vjepa_wam.sim.base.Policy`` protocol for a trained :class:`WorldActionModel`, built from
    plain parts; one batched decision runs the inference core (:class:`FastPolicyCore`).

    Args:
        model: the trained world-action model.
        encoder: its frozen visual encoder.
        text_encoder: its frozen text encoder (instruction embeddings, cached per distinct prompt).
        normalizer: the training data's state / action normalization.
        views: camera names in model order.
        euler_steps: Euler steps of the sampler.
        blind: zero every visual latent (the blind control; the encoder is not run).
        device: where to run; None = the model's device.
        noise_seed: seed of the per-episode flow noise (:class:`EpisodeNoise`); None draws from torch's global
            generator (rollouts then differ from run to run).
        options: inference-core switches; None: fp32, every exact rewrite.
        past_offset: control steps between the past and the current frame the model expects (metadata only).
        prompt_cache: most instructions whose embedding and text K/V are kept (least recently used dropped first).
    """

    def __init__(
        self,
        model: WorldActionModel,
        encoder: FrozenEncoder,
        text_encoder,
        normalizer: Normalizer,
        views: Sequence[str],
        euler_steps: int,
        blind: bool,
        device: torch.device | str | None = None,
        noise_seed: int | None = 0,
        options: InferenceOptions | None = None,
        past_offset: int = 4,
        prompt_cache: int = 256,
    ) -> None:
        if model.geometry.context_tubelets != 1:
            raise ValueError("rollouts observe one context tubelet ([past, current] frames per view)")
        if len(views) != model.geometry.views:
            raise ValueError(f"views {list(views)} do not match the model's {model.geometry.views} views")
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.encoder = encoder.to(self.device)
        self.text_encoder = text_encoder.to(self.device)
        self.normalizer, self.views, self.blind, self.past_offset = normalizer, list(views), blind, past_offset
        self.core = FastPolicyCore(model.to(self.device), None if blind else self.encoder, options,
                                   euler_steps=euler_steps)
        if prompt_cache < 1:
            raise ValueError(f"prompt_cache must be >= 1, got {prompt_cache}")
        self.prompt_cache = prompt_cache
        self._prompts: OrderedDict[str, Prompt] = OrderedDict()
        expert = model.expert
        self.chunk, self.action_dim, self.state_dim = expert.chunk, expert.action_dim, normalizer.state_dim
        self.noise = None if noise_seed is None else EpisodeNoise(noise_seed, (self.chunk, self.action_dim))

    @property
    def image_size(self) -> int:
        return self.encoder.contract.resolution

    @classmethod
    def from_module(cls, module, noise_seed: int | None = 0) -> WAMPolicy:
        """The policy of a world-action LightningModule (its model, frozen encoder, identity and statistics)."""
        from vjepa_wam.text import build_text_encoder

        if module.normalizer_state is None:
            raise ValueError("the module carries no normalization statistics (train it with a datamodule first)")
        wam = module.wam
        text = build_text_encoder(wam.text_encoder, wam.text_encoder_path, device=module.device)
        return cls(module.model, module.frozen_encoder, text, Normalizer.from_state_dict(module.normalizer_state),
                   wam.views, wam.euler_steps, wam.blind, module.device, noise_seed)

    @classmethod
    def from_config(cls, config: PolicyConfig, state_dict: dict[str, torch.Tensor], device: str = "cpu",
                    noise_seed: int | None = 0, options: InferenceOptions | None = None,
                    prompt_cache: int = 256) -> WAMPolicy:
        """The policy of a :class:`PolicyConfig` and its model weights (loaded strictly)."""
        model = config.build_model()
        model.load_state_dict(state_dict, strict=True)
        return cls(model.eval(), config.build_encoder(device), config.build_text_encoder(device),
                   config.build_normalizer(), config.model.views, config.model.euler_steps, config.model.blind, device,
                   noise_seed,
                   options, config.past_offset, prompt_cache)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", noise_seed: int | None = 0,
                        options: InferenceOptions | None = None) -> WAMPolicy:
        """The policy of a world-action Lightning checkpoint (read without the LightningModule)."""
        return cls.from_config(*read_checkpoint(path), device=device, noise_seed=noise_seed, options=options)

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str = "cpu", noise_seed: int | None = 0,
                        options: InferenceOptions | None = None) -> WAMPolicy:
        """The policy of an exported folder (``vjepa-wam export``: safetensors + config.json), loaded strictly."""
        from vjepa_wam.policy.export import read_export

        return cls.from_config(*read_export(directory), device=device, noise_seed=noise_seed, options=options)

    # -- one batched decision ----------------------------------------------------------------------------
    def prompt(self, instructions: Sequence[str]) -> Prompt:
        """The core's prompt batch; each distinct instruction is embedded once, alone (batch-independent), and kept
        while among the ``prompt_cache`` most recently used."""
        batch = {}
        for text in dict.fromkeys(instructions):
            if text in self._prompts:
                self._prompts.move_to_end(text)
            else:
                tokens, mask = self.text_encoder.encode([text])
                n = int(mask[0].sum())
                self._prompts[text] = self.core.prompt(tokens[:, :n].float(), None)
            batch[text] = self._prompts[text]
        while len(self._prompts) > self.prompt_cache:
            self._prompts.popitem(last=False)
        return Prompt.stack([batch[t] for t in instructions])

    def pixels(self, video_BVTCHW: torch.Tensor) -> torch.Tensor:
        """uint8 clips (B, V, 2, C, H, W) of any size -> the encoder's input (B*V, C, T', R, R) on the device."""
        return self.encoder.preprocess(video_BVTCHW.to(self.device))

    @torch.no_grad()
    def decide(self, pixels_XCTHW: torch.Tensor, state_BS: np.ndarray, instructions: Sequence[str],
               noise_BKA: torch.Tensor | None = None,
               prefixes: Sequence[ActionPrefix | None] | None = None) -> np.ndarray:
        """Raw (denormalized) action chunks (B, K, A) from preprocessed pixels, raw states and instructions; rows
        with a running plan (``prefixes``, the ``rtc`` execution mode) by real-time chunking."""
        state = self.normalizer.normalize_state(torch.as_tensor(np.asarray(state_BS, dtype=np.float32)))
        state = state.float().to(self.device)
        if self.blind:
            g = self.core.model.geometry
            inputs = torch.zeros(len(instructions), g.context_tokens, self.encoder.contract.dim, device=self.device)
        else:
            inputs = pixels_XCTHW
        noise = None if noise_BKA is None else noise_BKA.to(self.device)
        if prefixes is not None and any(p is not None for p in prefixes):
            actions = self._real_time_chunks(inputs, state, noise, self.prompt(instructions), prefixes)
        else:
            actions = self.core(inputs, state, noise, prompt=self.prompt(instructions))
        return self.normalizer.denormalize_actions(actions.cpu()).numpy()

    def _real_time_chunks(self, inputs: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor | None,
                          prompt: Prompt, prefixes: Sequence[ActionPrefix | None]) -> torch.Tensor:
        """RTC guided sampling (``vjepa_wam.control.rtc``) over the core's cached context and velocity."""
        from vjepa_wam.control.rtc import rtc_sample, stack_prefixes

        if noise_BKA is None:
            noise_BKA = torch.randn(len(prefixes), self.chunk, self.action_dim, device=self.device)
        targets = stack_prefixes(prefixes, self.chunk, lambda a: self.normalizer.normalize_actions(a).float(),
                                 self.device)
        velocity = self.core.velocity_fn(self.core.context(inputs, state_BS, prompt))
        return rtc_sample(velocity, noise_BKA.float(), *targets, steps=self.core.euler_steps)

    def noise_for(self, requests: Sequence[PolicyRequest]) -> torch.Tensor | None:
        """(B, K, A) flow noise of a batch: a request's own ``noise``, else its episode's next draw
        (:class:`EpisodeNoise`, restarted by ``first``), else (no noise seed) torch's global generator; None when
        every row would come from the global generator (the core then draws it)."""
        drawn_rows = [r for r in requests if r.noise is None]
        if self.noise is None and len(drawn_rows) == len(requests):
            return None
        drawn = iter(self.noise.draw([r.episode_id for r in drawn_rows], [r.first for r in drawn_rows])
                     if self.noise is not None and drawn_rows else ())
        shape = (self.chunk, self.action_dim)
        return torch.stack([torch.as_tensor(np.asarray(r.noise, dtype=np.float32)) if r.noise is not None
                            else next(drawn) if self.noise is not None else torch.randn(shape) for r in requests])

    def _video(self, requests: Sequence[PolicyRequest]) -> torch.Tensor:
        """(B, V, 2, C, H, W) uint8 in the model's view order (by name, else by position)."""
        clips = [np.stack([r.frames[n] for n in r.view_names(self.views)]) for r in requests]  # (V, 2, H, W, 3)
        return torch.from_numpy(np.stack(clips)).permute(0, 1, 2, 5, 3, 4).contiguous()

    def act(self, requests: Sequence[PolicyRequest]) -> list[np.ndarray]:
        if not requests:
            return []
        return self.answer(requests, None if self.blind else self.pixels(self._video(requests)))

    def answer(self, requests: Sequence[PolicyRequest], pixels_XCTHW: torch.Tensor | None) -> list[np.ndarray]:
        """The chunks of ``requests`` from their preprocessed pixels (:meth:`pixels`): where a request's fields
        (state, instruction, noise, prefix) become :meth:`decide`'s arguments, for this process and the server."""
        states = np.stack([np.asarray(r.state, dtype=np.float32) for r in requests])
        return list(self.decide(pixels_XCTHW, states, [r.instruction for r in requests], self.noise_for(requests),
                                [r.prefix for r in requests]))
