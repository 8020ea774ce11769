"""A persistent prompt-embedding cache: each distinct prompt is encoded once, ever.

Layout (``directory`` chosen by the caller)::

    <directory>/<key>/encoder.json     identity of the encoder, template, max length (human readable)
    <directory>/<key>/<sha1>.pt        {"text", "tokens" (L, E) float32, "mask" (L,) bool}

``key`` hashes the encoder identity, the prompt template and the max length, so changing any of them
never reuses stale embeddings.  Prompts are encoded one at a time (no padding effects), so a prompt
maps to the same tensor whatever batch it arrives in; files are written atomically (temp + rename), so
concurrent workers at worst encode a prompt twice, identically.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from vjepa_wam.core.io import save_torch_atomic, write_text_atomic
from vjepa_wam.text.base import FrozenTextEncoder

DEFAULT_TEMPLATE = "{instruction}"


def _sha1(text: str) -> str:
    return hashlib.sha1(text.encode("utf-8")).hexdigest()


class PromptCache:
    """Disk-backed cache of ``(tokens_LE, mask_L)`` per (encoder, template, max length, prompt).

    Args:
        directory: root directory of the cache (created on first write).
        template: format string applied to every instruction, with one ``{instruction}`` field.
    """

    def __init__(self, directory: str | Path, template: str = DEFAULT_TEMPLATE) -> None:
        if "{instruction}" not in template:
            raise ValueError(f"prompt template {template!r} must contain the field '{{instruction}}'")
        self.directory, self.template = Path(directory), template
        self._memory: dict[tuple[str, str], tuple[torch.Tensor, torch.Tensor]] = {}

    def key(self, encoder: FrozenTextEncoder) -> str:
        """Directory name for ``encoder`` under this template."""
        return _sha1(json.dumps(self._description(encoder), sort_keys=True))[:16]

    def _description(self, encoder: FrozenTextEncoder) -> dict:
        return {"encoder": encoder.identity(), "template": self.template, "max_length": encoder.max_length}

    def get(self, encoder: FrozenTextEncoder, prompt: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (L, E) float32 and mask (L,) bool of ``template.format(instruction=prompt)``."""
        text = self.template.format(instruction=prompt)
        key = self.key(encoder)
        if (key, text) in self._memory:
            return self._memory[(key, text)]
        file = self.directory / key / f"{_sha1(text)}.pt"
        if file.is_file():
            entry = torch.load(file, map_location="cpu", weights_only=True)
            if entry["text"] != text:
                raise ValueError(f"{file}: cached text {entry['text']!r} does not match {text!r}")
        else:
            tokens, mask = encoder.encode([text])
            entry = {"text": text, "tokens": tokens[0].cpu(), "mask": mask[0].cpu()}
            self._write_manifest(encoder, key)
            save_torch_atomic(entry, file)
        self._memory[(key, text)] = (entry["tokens"], entry["mask"])
        return self._memory[(key, text)]

    def get_batch(self, encoder: FrozenTextEncoder, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Cached prompts padded to the longest: (B, L, E) float32 (zeros at padding), (B, L) bool."""
        return stack_prompts([self.get(encoder, p) for p in prompts])

    def _write_manifest(self, encoder: FrozenTextEncoder, key: str) -> None:
        manifest = self.directory / key / "encoder.json"
        if manifest.is_file():
            return
        manifest.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(manifest, json.dumps(self._description(encoder), indent=2, sort_keys=True))


def stack_prompts(items: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad per-prompt ``(tokens_LE, mask_L)`` to the longest: ((B, L, E), (B, L))."""
    if not items:
        raise ValueError("stack_prompts: expected at least one prompt")
    length, dim = max(t.shape[0] for t, _ in items), items[0][0].shape[-1]
    tokens = torch.zeros(len(items), length, dim, dtype=items[0][0].dtype)
    mask = torch.zeros(len(items), length, dtype=torch.bool)
    for i, (t, m) in enumerate(items):
        tokens[i, : t.shape[0]], mask[i, : m.shape[0]] = t, m
    return tokens, mask
