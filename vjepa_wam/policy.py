"""The trainer-side rollout policy: simulator requests -> one batched imagine-then-act forward pass.

``WAMPolicy.act(requests)`` stacks the [past, current] frames of every view of every pending request into one
uint8 clip (B, V, 2, C, H, W), runs the frozen encoder's context call, the predictor once and the expert's Euler
steps, and returns denormalized action chunks.  Instruction embeddings are computed once per distinct prompt.
The flow-matching noise of each chunk comes from its episode's own generator (:class:`EpisodeNoise`), so an
evaluation is reproducible: the same checkpoint, seed and episodes give the same rollouts whatever the number of
simulator workers and however their requests were batched.

Shape letters as in ``vjepa_wam/constants.py``.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import torch


class EpisodeNoise:
    """Flow-matching start noise drawn per episode: one generator per ``episode_id``, seeded from ``seed`` and the
    id (CRC-32, the same in every process), so an episode's k-th chunk gets the same noise in any batch.

    Args:
        seed: the evaluation's noise seed (another seed re-rolls the policy noise of every episode).
        shape: the noise of one chunk, (K, A).
    """

    def __init__(self, seed: int, shape: tuple[int, int]) -> None:
        self.seed, self.shape = int(seed), tuple(shape)
        self._generators: dict[str, torch.Generator] = {}

    def episode_seed(self, episode_id: str) -> int:
        return zlib.crc32(f"{self.seed}:{episode_id}".encode())

    def draw(self, episode_ids: Sequence[str]) -> torch.Tensor:
        """(B, K, A) noise, row b from episode ``episode_ids[b]``'s generator."""
        rows = []
        for episode_id in episode_ids:
            generator = self._generators.get(episode_id)
            if generator is None:
                generator = self._generators[episode_id] = torch.Generator().manual_seed(self.episode_seed(episode_id))
            rows.append(torch.randn(self.shape, generator=generator))
        return torch.stack(rows)


class WAMPolicy:
    """Implements the ``vjepa_wam.sim.base.Policy`` protocol for a trained :class:`WorldActionTraining`.

    Args:
        module: the LightningModule (its model, frozen encoder, text encoder identity, normalizer, views).
        device: where to run; None = the module's device.
        noise_seed: seed of the per-episode flow noise (:class:`EpisodeNoise`); None draws from torch's global
            generator (rollouts then differ from run to run).
    """

    def __init__(self, module, device: torch.device | str | None = None, noise_seed: int | None = 0) -> None:
        from vjepa_wam.data.normalization import Normalizer
        from vjepa_wam.text import build_text_encoder

        if module.normalizer_state is None:
            raise ValueError("the module carries no normalization statistics (train it with a datamodule first)")
        if module.hparams.context_tubelets != 1:
            raise ValueError("rollouts observe one context tubelet ([past, current] frames per view)")
        self.module = module
        self.device = torch.device(device) if device is not None else module.device
        self.normalizer = Normalizer.from_state_dict(module.normalizer_state)
        hp = module.hparams
        self.text_encoder = build_text_encoder(hp.text_encoder, hp.text_encoder_path, device=self.device)
        self._text_cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        expert = module.model.expert
        self.noise = None if noise_seed is None else EpisodeNoise(noise_seed, (expert.chunk, expert.action_dim))

    @classmethod
    def from_module(cls, module, noise_seed: int | None = 0) -> WAMPolicy:
        return cls(module, noise_seed=noise_seed)

    def _text(self, prompts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        missing = [p for p in dict.fromkeys(prompts) if p not in self._text_cache]
        if missing:
            tokens, mask = self.text_encoder.encode(list(missing))
            for i, p in enumerate(missing):
                n = int(mask[i].sum())
                self._text_cache[p] = (tokens[i, :n].float(), mask[i, :n])
        length = max(self._text_cache[p][0].shape[0] for p in prompts)
        dim = self._text_cache[prompts[0]][0].shape[-1]
        tokens_BLE = torch.zeros(len(prompts), length, dim)
        mask_BL = torch.zeros(len(prompts), length, dtype=torch.bool)
        for i, p in enumerate(prompts):
            t, m = self._text_cache[p]
            tokens_BLE[i, : t.shape[0]], mask_BL[i, : m.shape[0]] = t.cpu(), m.cpu()
        return tokens_BLE.to(self.device), mask_BL.to(self.device)

    def _video(self, requests) -> torch.Tensor:
        """(B, V, 2, C, H, W) uint8 in the module's view order (by name, else by position)."""
        views = self.module.views
        clips = []
        for r in requests:
            cams = list(r.frames)
            names = views if all(v in r.frames for v in views) else cams
            if len(names) != len(views):
                raise ValueError(
                    f"request of episode {r.episode_id} has cameras {cams}, the model expects views {views}"
                )
            clips.append(np.stack([r.frames[n] for n in names]))  # (V, 2, H, W, 3)
        video = torch.from_numpy(np.stack(clips)).permute(0, 1, 2, 5, 3, 4)
        return video.contiguous().to(self.device)

    @torch.no_grad()
    def act(self, requests) -> list[np.ndarray]:
        if not requests:
            return []
        module = self.module
        batch = {"video": self._video(requests)}
        text, text_mask = self._text([r.instruction for r in requests])
        state = torch.from_numpy(np.stack([np.asarray(r.state, dtype=np.float32) for r in requests]))
        state = self.normalizer.normalize_state(state).float().to(self.device)
        enc = module.frozen_encoder
        context = enc.encode_context(batch["video"], 1).float()
        if module.hparams.blind:
            context = torch.zeros_like(context)
        noise = None if self.noise is None else self.noise.draw([r.episode_id for r in requests]).to(self.device)
        actions = module.model.predict_actions(context, text, text_mask, state, steps=module.hparams.euler_steps,
                                               noise_BKA=noise)
        actions = self.normalizer.denormalize_actions(actions.float().cpu())
        return [a.numpy() for a in actions]


class TemporalEnsemble:
    """Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023) around any ``Policy``.

    Each episode asks for a chunk every ``exec_steps`` executed actions, so the chunks of its last few requests
    all predict the steps about to run.  The returned chunk's first ``exec_steps`` rows are the weighted mean of
    every stored prediction for that step, weights ``exp(-decay * i)`` with ``i = 0`` the oldest (ACT's
    convention: older plans count more, which damps a plan that flips between two targets); later rows are the
    newest chunk's.  Replanning frequency and cost are unchanged.  History is kept per ``episode_id``.

    Args:
        policy: the wrapped policy (returns (K, A) raw chunks).
        exec_steps: actions the simulator executes per request (the suite's ``exec_steps``).
        decay: the weight decay per newer chunk (0: a plain mean).
    """

    def __init__(self, policy, exec_steps: int, decay: float = 0.1) -> None:
        if exec_steps < 1 or decay < 0:
            raise ValueError(f"TemporalEnsemble: exec_steps must be >= 1 and decay >= 0 (got {exec_steps}, {decay})")
        self.policy, self.exec_steps, self.decay = policy, int(exec_steps), float(decay)
        self._history: dict[str, list[tuple[int, np.ndarray]]] = {}  # episode -> (steps since issued, chunk)

    def act(self, requests) -> list[np.ndarray]:
        chunks = self.policy.act(requests)
        out = []
        for request, chunk in zip(requests, chunks, strict=True):
            if len(chunk) < self.exec_steps:
                raise ValueError(
                    f"episode {request.episode_id}: a chunk of {len(chunk)} actions for exec_steps {self.exec_steps}"
                )
            older = self._history.get(request.episode_id, [])
            history = [(age + self.exec_steps, c) for age, c in older if age + self.exec_steps < len(c)]
            history.append((0, chunk))  # oldest first
            self._history[request.episode_id] = history
            blended = np.array(chunk, copy=True)
            for j in range(self.exec_steps):
                predictions = np.stack([c[age + j] for age, c in history if age + j < len(c)])
                weights = np.exp(-self.decay * np.arange(len(predictions)))
                blended[j] = weights @ predictions / weights.sum()
            out.append(blended)
        return out
