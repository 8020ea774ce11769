"""Caches of frozen-encoder outputs: latent shards (visual) and prompt embeddings (text).

Latent shards live in ``<root>/latents/<encoder name>-<contract key>-<precision>/``: ``manifest.json``
(encoder identity, precision, sample geometry, views, shard list) and ``shards/latents-%06d.tar``, one
per episode shard, one record per training sample (episode, decision step):

    <key>.meta.json     sample id, episode id, t, instructions, per-tensor scales (fp8)
    <key>.context.npy   context latents (Nc, D), raw encoder output of the context tubelets
    <key>.target.npy    target latents (Nf, D), layer-normed (no affine) encoder output at the future tubelets
    <key>.state.npy     raw state at offset 0 (S,) float32
    <key>.actions.npy   raw action chunk (K, A) float32          (when the cache was built with chunk > 0)
    <key>.mask.npy      chunk validity (K, A) bool

State and actions are stored raw: normalization happens in the datamodule, so a different
normalization mode does not need a new cache.  Precisions: ``bf16`` (stored as its uint16 bits),
``fp16`` and ``fp8`` (float8 e4m3 bits with one absmax scale per tensor).  Tokens are read back in
bf16 (fp16 for fp16).

Prompt embeddings live in ``<root>/text/<text encoder name>/``: ``index.json`` (identity, width, and per
prompt the [offset, length] of its valid tokens) and ``tokens.npy`` (all valid tokens, (L_total, E),
bf16 bits), memory-mapped by every dataloader worker.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vjepa_wam.data.shards import check_shard_entries, npy_bytes, npy_load
from vjepa_wam.core.io import atomic_path, read_json, write_json_atomic

LATENT_FORMAT = "vjepa_wam.latents/1"
TEXT_FORMAT = "vjepa_wam.text/1"
CONTEXT, TARGET, STATE_MEMBER, ACTIONS_MEMBER, MASK_MEMBER = (
    "context.npy",
    "target.npy",
    "state.npy",
    "actions.npy",
    "mask.npy",
)
FP8_MAX = 448.0  # largest finite float8 e4m3fn


def latent_members(chunk: int) -> tuple[str, ...]:
    """The members every latent record has (the action chunk and its mask when the cache stores chunks)."""
    return ("meta.json", CONTEXT, TARGET, STATE_MEMBER) + ((ACTIONS_MEMBER, MASK_MEMBER) if chunk else ())


def latent_dir_name(encoder: str, contract_key: str, precision: str) -> str:
    return f"{encoder}-{contract_key}-{precision}"


def latent_dir(root: str | Path, encoder: str, contract_key: str, precision: str) -> Path:
    return Path(root) / "latents" / latent_dir_name(encoder, contract_key, precision)


# -- precision codecs ------------------------------------------------------------------------------------
class LatentCodec:
    """float tensor (N, D) <-> npy bytes at one storage precision."""

    read_dtype = torch.bfloat16

    def encode(self, x_ND: torch.Tensor) -> tuple[bytes, float]:
        raise TypeError(f"{type(self).__name__} does not encode")

    def decode(self, data: bytes, scale: float) -> torch.Tensor:
        raise TypeError(f"{type(self).__name__} does not decode")


class Bf16Codec(LatentCodec):
    def encode(self, x_ND: torch.Tensor) -> tuple[bytes, float]:
        return npy_bytes(x_ND.detach().to("cpu", torch.bfloat16).view(torch.int16).numpy().view(np.uint16)), 1.0

    def decode(self, data: bytes, scale: float) -> torch.Tensor:
        return torch.from_numpy(npy_load(data).view(np.int16).copy()).view(torch.bfloat16)


class Fp16Codec(LatentCodec):
    read_dtype = torch.float16

    def encode(self, x_ND: torch.Tensor) -> tuple[bytes, float]:
        return npy_bytes(x_ND.detach().to("cpu", torch.float16).numpy()), 1.0

    def decode(self, data: bytes, scale: float) -> torch.Tensor:
        return torch.from_numpy(npy_load(data).copy())


class Fp8Codec(LatentCodec):
    """float8 e4m3fn with one absmax scale per tensor (kept in the record's meta.json)."""

    def encode(self, x_ND: torch.Tensor) -> tuple[bytes, float]:
        x = x_ND.detach().to("cpu", torch.float32)
        scale = float(x.abs().max().clamp_min(1e-12)) / FP8_MAX
        q = (x / scale).to(torch.float8_e4m3fn).view(torch.uint8).numpy()
        return npy_bytes(q), scale

    def decode(self, data: bytes, scale: float) -> torch.Tensor:
        q = torch.from_numpy(npy_load(data).copy()).view(torch.float8_e4m3fn)
        return (q.float() * scale).to(torch.bfloat16)


PRECISIONS: dict[str, type[LatentCodec]] = {"bf16": Bf16Codec, "fp16": Fp16Codec, "fp8": Fp8Codec}


def latent_codec(precision: str) -> LatentCodec:
    if precision not in PRECISIONS:
        raise ValueError(f"unknown latent precision {precision!r}; expected one of {sorted(PRECISIONS)}")
    return PRECISIONS[precision]()


def record_key(episode_id: str, t: int) -> str:
    return f"{episode_id}__t{t:06d}"


def load_latent_manifest(directory: str | Path) -> dict:
    path = Path(directory) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: build the cache with `vjepa-wam-prep latents --root <root> --config "
            "<this run's config>`"
        )
    manifest = read_json(path)
    check_shard_entries(manifest, path, LATENT_FORMAT, "samples")
    return manifest


def check_encoder_identity(manifest: dict, directory: str | Path, expected: dict) -> None:
    """Raise naming both identities when the cache was built by another encoder: its name, its preprocessing contract
    or the content (sha256) of its weights; the weights' path is shown but not compared (a moved file is the same)."""
    found = manifest["encoder"]
    compared, shown = ("name", "weights_sha256", "key"), ("name", "weights", "weights_sha256", "key")
    if any(found.get(k) != expected.get(k) for k in compared):
        raise ValueError(
            f"latent cache {directory} was built by encoder { ({k: found.get(k) for k in shown}) }, but the model uses "
            f"{ ({k: expected.get(k) for k in shown}) }: rebuild it with `vjepa-wam-prep latents --config "
            f"<this run's config>` (encoder {expected.get('name')!r} and its weights), or set "
            "model.init_args.wam.encoder / encoder_weights to the cached ones"
        )


# -- text --------------------------------------------------------------------------------------------
def text_dir(root: str | Path, text_encoder: str) -> Path:
    return Path(root) / "text" / text_encoder


@dataclass
class TextTokenCache:
    """Read side of a prompt-embedding cache; :meth:`lookup` returns (L_i, E) bf16 tokens of a prompt.

    Args:
        directory: ``<root>/text/<text encoder name>``.
    """

    directory: Path

    def __post_init__(self) -> None:
        self.directory = Path(self.directory)
        index_path = self.directory / "index.json"
        if not index_path.is_file():
            raise FileNotFoundError(
                f"{index_path} not found: embed the prompts once with "
                "`vjepa-wam-prep text --root <root> --text-encoder NAME`"
            )
        self.index = read_json(index_path)
        self.prompts: dict[str, list[int]] = self.index["prompts"]
        self.dim = int(self.index["dim"])
        self._tokens: np.ndarray | None = None

    @property
    def identity(self) -> dict:
        return self.index["identity"]

    def lookup(self, prompt: str) -> torch.Tensor:
        if prompt not in self.prompts:
            raise KeyError(f"prompt {prompt!r} not in the text cache {self.directory}: re-run `vjepa-wam-prep text`")
        if self._tokens is None:  # opened lazily, so each dataloader worker maps it itself
            self._tokens = np.load(self.directory / "tokens.npy", mmap_mode="r")
        offset, length = self.prompts[prompt]
        return torch.from_numpy(np.array(self._tokens[offset : offset + length]).view(np.int16)).view(torch.bfloat16)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_tokens": None}


def write_text_index(
    directory: Path, identity: dict, dim: int, tokens_LE: list[torch.Tensor], prompts: list[str]
) -> None:
    """Write ``tokens.npy`` and ``index.json`` for the given prompts (valid tokens only, in prompt order)."""
    directory.mkdir(parents=True, exist_ok=True)
    offsets, at = {}, 0
    for prompt, tokens in zip(prompts, tokens_LE):
        offsets[prompt] = [at, int(tokens.shape[0])]
        at += int(tokens.shape[0])
    flat = (
        torch.cat([t.to(torch.bfloat16) for t in tokens_LE]) if tokens_LE else torch.zeros(0, dim, dtype=torch.bfloat16)
    )
    with atomic_path(directory / "tokens.npy") as tmp, open(tmp, "wb") as f:
        np.save(f, flat.view(torch.int16).numpy().view(np.uint16), allow_pickle=False)
    write_json_atomic(
        directory / "index.json",
        {"format": TEXT_FORMAT, "identity": identity, "dim": dim, "dtype": "bfloat16", "prompts": offsets},
    )
