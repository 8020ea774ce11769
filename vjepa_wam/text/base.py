"""The frozen text encoder interface: prompts -> token features and a validity mask.

``encode(prompts)`` returns ``(tokens_BLE float32, mask_BL bool)``: L is the longest tokenized prompt of
the batch (at most ``max_length``), features at padded positions are zero, ``mask`` is True at valid
tokens.  Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn


class FrozenTextEncoder(nn.Module, abc.ABC):
    """A frozen text encoder: eval mode, no gradients, rebuilt from (name, path).

    Args:
        name: registry name.
        dim: feature width E.
        max_length: token budget per prompt (longer prompts are truncated).
        path: weights directory or hub id it was built from (``None`` for built-in weights).
    """

    def __init__(self, name: str, dim: int, max_length: int, path: str | None = None) -> None:
        super().__init__()
        self.name, self.dim, self.max_length, self.path = name, dim, max_length, path

    @abc.abstractmethod
    def encode_batch(self, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokenize (pad to longest, truncate to ``max_length``) and encode: ((B, L, E), (B, L) bool)."""

    def freeze(self) -> FrozenTextEncoder:
        self.requires_grad_(False)
        return self.eval()

    def train(self, mode: bool = True) -> FrozenTextEncoder:  # always eval: frozen
        return super().train(False)

    def identity(self) -> dict:
        """What caches and checkpoints record to tell encoders apart."""
        return {"name": self.name, "path": self.path, "dim": self.dim, "max_length": self.max_length}

    @torch.no_grad()
    def encode(self, prompts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token features (B, L, E) float32 with zeros at padding, and the mask (B, L) bool."""
        if isinstance(prompts, str) or not prompts or not all(isinstance(p, str) for p in prompts):
            raise ValueError(f"{self.name}: expected a non-empty list of prompt strings, got {prompts!r}")
        tokens, mask = self.encode_batch(list(prompts))
        mask = mask.bool()
        return tokens.float().masked_fill(~mask[..., None], 0.0), mask


class HFTextEncoder(FrozenTextEncoder):
    """A transformers tokenizer + encoder model; features = last hidden state.

    Args:
        name: registry name.
        model: the encoder (``T5EncoderModel``, ``BertModel``, ...).
        tokenizer: its tokenizer.
        dim: feature width.
        max_length: token budget per prompt.
        path: directory or hub id it was loaded from.
    """

    def __init__(self, name: str, model: nn.Module, tokenizer: object, dim: int, max_length: int, path: str) -> None:
        super().__init__(name, dim, max_length, path)
        self.model, self.tokenizer = model, tokenizer

    def encode_batch(self, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        batch = self.tokenizer(  # type: ignore[operator]
            prompts, padding="longest", truncation=True, max_length=self.max_length, return_tensors="pt"
        )
        device = next(self.model.parameters()).device
        ids, mask = batch["input_ids"].to(device), batch["attention_mask"].to(device)
        return self.model(input_ids=ids, attention_mask=mask).last_hidden_state, mask.bool()


def load_pretrained(model_cls: type, path: str, **kwargs: object) -> nn.Module:
    """``model_cls.from_pretrained(path)`` for a local directory or hub id; strict for what is run.

    Missing or mis-shaped weights raise ValueError naming them (keys of parts not run, e.g. the T5
    decoder of a full checkpoint, are expected extras); an unavailable path raises FileNotFoundError.
    """
    local = Path(path).expanduser()
    if not local.exists() and (path.count("/") != 1 or path.startswith((".", "/", "~"))):
        raise FileNotFoundError(f"text encoder weights {path!r}: no such directory (and not a hub id 'org/name')")
    try:
        model, info = model_cls.from_pretrained(
            str(local) if local.exists() else path, output_loading_info=True, **kwargs
        )
    except OSError as err:  # offline and uncached, unknown repo, missing files
        raise FileNotFoundError(f"text encoder weights {path!r} could not be loaded: {err}") from err
    bad = sorted(info["missing_keys"]) + sorted(str(k) for k in info["mismatched_keys"])
    if bad:
        raise ValueError(f"{path}: weights do not match {model_cls.__name__}: missing/mis-shaped {bad[:40]}")
    return model


def load_tokenizer(path: str) -> object:
    from transformers import AutoTokenizer

    local = Path(path).expanduser()
    try:
        return AutoTokenizer.from_pretrained(str(local) if local.exists() else path)
    except OSError as err:
        raise FileNotFoundError(f"tokenizer {path!r} could not be loaded: {err}") from err
