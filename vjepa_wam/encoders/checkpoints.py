"""Reading official weight files and loading them strictly into frozen encoders.

Every family loads its released weights through :func:`load_strict`: a missing, unexpected or mis-shaped
key is one ``ValueError`` that names the file and lists the offending keys.  Formats differ only in how
the raw state dict is found (a container key such as ``ema_encoder``, a prefix such as
``module.backbone.``) and in which sub-models of the file are not run (a predictor, a decoder, a
projector); those are declared per family as skipped prefixes, never guessed.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
from torch import nn

from vjepa_wam.core.io import sha256_file

SAFETENSORS_INDEXES = ("model.safetensors.index.json", "diffusion_pytorch_model.safetensors.index.json")
SAFETENSORS_FILES = ("model.safetensors", "diffusion_pytorch_model.safetensors")
HUB_PATTERNS = ("*.json", "*.safetensors")  # configs and safetensors weights only (no duplicate .bin / .pth)


def resolve_weights(weights: str) -> Path:
    """A local file/directory, or a Hugging Face hub id fetched with ``huggingface_hub`` when online.

    Raises ``FileNotFoundError`` when the path does not exist and the hub id cannot be resolved (for
    example offline with ``HF_HUB_OFFLINE=1`` and nothing cached).
    """
    path = Path(weights).expanduser()
    if path.exists():
        return path
    if weights.count("/") != 1 or weights.startswith((".", "/", "~")):
        raise FileNotFoundError(f"weights {weights!r}: no such file or directory (and not a hub id 'org/name')")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        return Path(snapshot_download(repo_id=weights, allow_patterns=list(HUB_PATTERNS)))
    except (LocalEntryNotFoundError, HfHubHTTPError) as err:  # offline and uncached, unknown or gated repo
        raise FileNotFoundError(
            f"weights {weights!r}: not a local path and the hub id could not be fetched: {err}"
        ) from err


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: expected a JSON config file")
    with open(path) as fh:
        return json.load(fh)


def _safetensors_files(directory: Path) -> list[Path]:
    for index_name in SAFETENSORS_INDEXES:
        index = directory / index_name
        if index.is_file():
            shards = sorted(set(read_json(index)["weight_map"].values()))
            return [directory / s for s in shards]
    for name in SAFETENSORS_FILES:
        if (directory / name).is_file():
            return [directory / name]
    raise FileNotFoundError(
        f"{directory}: no safetensors weights (expected one of {SAFETENSORS_FILES + SAFETENSORS_INDEXES})"
    )


def read_safetensors(path: Path, prefix: str = "") -> dict[str, torch.Tensor]:
    """Tensors of a ``.safetensors`` file or a (sharded) directory whose key starts with ``prefix``."""
    from safetensors import safe_open

    files = _safetensors_files(path) if path.is_dir() else [path]
    state: dict[str, torch.Tensor] = {}
    for file in files:
        if not file.is_file():
            raise FileNotFoundError(f"{file}: safetensors shard listed in the index is missing")
        with safe_open(str(file), framework="pt", device="cpu") as fh:
            for key in fh.keys():  # noqa: SIM118 (safe_open is not a mapping)
                if key.startswith(prefix):
                    state[key] = fh.get_tensor(key)
    return state


def read_torch(path: Path) -> dict:
    """A ``.pt``/``.pth``/``.bin`` checkpoint (tensors and plain containers only), memory-mapped."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: expected a checkpoint file")
    obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    if not isinstance(obj, Mapping):
        raise TypeError(f"{path}: expected a dict checkpoint, got {type(obj).__name__}")
    return dict(obj)


def read_state_file(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from a single safetensors or torch file."""
    return read_safetensors(path) if path.suffix == ".safetensors" else read_torch(path)


def select(checkpoint: Mapping, key: str, source: Path | str) -> dict[str, torch.Tensor]:
    """The state dict stored under ``key`` of a training checkpoint (e.g. ``ema_encoder``)."""
    if key not in checkpoint:
        raise ValueError(f"{source}: checkpoint has no {key!r} entry; top-level keys: {sorted(checkpoint)}")
    state = checkpoint[key]
    if not isinstance(state, Mapping):
        raise TypeError(f"{source}: checkpoint[{key!r}] is a {type(state).__name__}, expected a state dict")
    return dict(state)


def strip_prefix(state: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """Remove ``prefix`` from the keys that carry it; other keys stay (and are reported if unexpected)."""
    return {k.removeprefix(prefix): v for k, v in state.items()}


def drop_prefixes(state: Mapping[str, torch.Tensor], prefixes: Iterable[str]) -> dict[str, torch.Tensor]:
    """Drop the keys of sub-models a family does not run (a predictor, a decoder, a projector)."""
    prefixes = tuple(prefixes)
    return {k: v for k, v in state.items() if not (prefixes and k.startswith(prefixes))}


def state_mismatches(module: nn.Module, state: Mapping[str, torch.Tensor]) -> list[str]:
    """Human-readable list of missing, unexpected and mis-shaped keys (empty when they match exactly)."""
    expected = module.state_dict()
    issues = [f"missing {k}" for k in expected if k not in state]
    issues += [f"unexpected {k}" for k in state if k not in expected]
    issues += [
        f"mis-shaped {k}: file {tuple(v.shape)} vs expected {tuple(expected[k].shape)}"
        for k, v in state.items()
        if k in expected and tuple(v.shape) != tuple(expected[k].shape)
    ]
    return issues


def load_strict(module: nn.Module, state: Mapping[str, torch.Tensor], source: Path | str) -> None:
    """Load ``state`` into ``module`` exactly; any difference is one ValueError naming the file and keys."""
    issues = state_mismatches(module, state)
    if issues:
        shown = "; ".join(issues[:40]) + (f"; ... ({len(issues) - 40} more)" if len(issues) > 40 else "")
        raise ValueError(f"{source}: weights do not match {type(module).__name__} ({len(issues)} keys): {shown}")
    module.load_state_dict(dict(state), strict=True)


def load_hf_pretrained(model_cls: type, path: Path, **config_overrides: object) -> nn.Module:
    """``model_cls.from_pretrained(path)`` (transformers renames legacy keys itself), strictly.

    transformers reports, instead of raising, missing / unexpected / mis-shaped keys; any of them here is
    one ValueError naming the directory and the keys.
    """
    model, info = model_cls.from_pretrained(
        str(path), output_loading_info=True, ignore_mismatched_sizes=True, **config_overrides
    )
    issues = [f"missing {k}" for k in sorted(info["missing_keys"])]
    issues += [f"unexpected {k}" for k in sorted(info["unexpected_keys"])]
    issues += [f"mis-shaped {k}: file {tuple(a)} vs expected {tuple(b)}" for k, a, b in sorted(info["mismatched_keys"])]
    if issues:
        raise ValueError(f"{path}: weights do not match {model_cls.__name__} ({len(issues)} keys): {'; '.join(issues)}")
    return model


def is_hf_dir(path: Path, key: str = "model_type") -> bool:
    """A directory whose ``config.json`` carries ``key`` (transformers: model_type; diffusers: _class_name)."""
    config = path / "config.json"
    return path.is_dir() and config.is_file() and key in read_json(config)


_DIGESTS: dict[tuple[str, int, int], str] = {}


def _file_digest(path: Path) -> str:
    stat = path.stat()
    memo = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if memo not in _DIGESTS:
        _DIGESTS[memo] = sha256_file(path, chunk=1 << 23)
    return _DIGESTS[memo]


def weights_digest(weights: str | None) -> str | None:
    """sha256 of the weights' content (a file; a directory: its files' names and digests), None without weights.

    What a latent cache and a checkpoint compare, so that a moved or renamed file is the same encoder and a replaced
    file at the same path is not.  Memoized per (path, size, mtime) within a process.
    """
    if weights is None:
        return None
    path = resolve_weights(weights)
    if path.is_file():
        return _file_digest(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f"{f.relative_to(path).as_posix()}\0{_file_digest(f)}\n".encode())
    return h.hexdigest()
