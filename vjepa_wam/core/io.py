"""Writing files: atomically (a temporary file beside the target, then ``os.replace``) and MP4 videos (PyAV).

Every file the project writes in place goes through :func:`atomic_path` (or the text / bytes / JSON shorthands and
:func:`save_torch_atomic` for ``torch.save``), so a reader, a crash or a second process never sees a half-written
file: the temporary file lives in the target's directory (the rename stays on one file system, hence atomic),
carries the writer's pid (two processes writing the same file never share a temporary file), is flushed to disk
before the rename and removed when the write fails.  :func:`write_video` is the one MP4 encoder (episode shards,
rollout videos, synthetic LeRobot datasets); :func:`append_jsonl` the one appending writer (the resumable record
logs); :func:`sha256_file` the one streamed file hash.  Reading: :func:`read_json` is the one JSON reader of the
files a user points us at (manifests, stats, indexes), and :class:`DataError` the error for a file that is not what
it claims to be.  This module imports nothing else of ``vjepa_wam``.

Shape letters as in ``vjepa_wam/core/constants.py``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from fractions import Fraction
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np


class DataError(ValueError):
    """A file that is not what it claims to be (a data problem: the consoles exit 1), its message naming the file."""


def read_json(path: str | Path) -> Any:
    """The JSON document at ``path``; a file that is not JSON raises :class:`DataError` naming it and the position
    (1-based line and column, as an editor shows them)."""
    path = Path(path)
    try:
        return json.loads(path.read_bytes())
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: not a JSON file (byte {err.start} is not UTF-8 text)") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON: {err.msg} (line {err.lineno}, column {err.colno}, char {err.pos}): "
                        "restore the file or write it again") from None


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path to write instead of ``path``; on a clean exit it replaces ``path``, on an error it is removed.

    The temporary name is ``<name>.<pid>.tmp`` in ``path``'s directory (which must exist); stale ``*.tmp`` files
    of an interrupted process are the resumable writers' to clean up.
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def append_jsonl(path: str | Path, record: Mapping[str, Any]) -> None:
    """One JSON line (sorted keys) appended to ``path`` and fsynced: the resumable record logs, where a crash can
    leave at most a torn last line (no newline), which their readers cut off."""
    with open(path, "a") as handle:
        handle.write(json.dumps(dict(record), sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def write_json_atomic(path: str | Path, obj: Any, indent: int = 1, sort_keys: bool = True) -> Path:
    """JSON and a final newline (sorted keys by default: the same object always gives the same bytes)."""
    return write_text_atomic(path, json.dumps(obj, sort_keys=sort_keys, indent=indent) + "\n")


def save_torch_atomic(obj: object, path: str | Path) -> Path:
    """``torch.save`` of ``obj`` to ``path`` atomically (parent folders created); torch is imported on first use."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def write_video(
    target: str | Path | BinaryIO,
    frames_THWC: np.ndarray,
    fps: float,
    codec: str = "libx264",
    pix_fmt: str = "yuv420p",
    options: Mapping[str, str] | None = None,
    threads: int | None = None,
) -> None:
    """Encode uint8 RGB frames (T, H, W, 3) into an MP4 with PyAV: one frame per 1/fps, then the encoder flushed.

    Args:
        target: a file path (written atomically) or a writable binary file object (e.g. ``io.BytesIO``).
        frames_THWC: the frames; yuv420p needs even H and W.
        fps: frame rate (the stream's time base is 1/fps).
        codec: PyAV encoder name (``libx264``, ``libsvtav1``, ...).
        pix_fmt: the stream's pixel format (``yuv420p``; ``yuv444p`` keeps full-resolution colour).
        options: encoder options (``{"crf": "18"}``).
        threads: encoder threads (1: the bitstream depends on the pixels only; None: the encoder's default).
    """
    if frames_THWC.ndim != 4 or frames_THWC.shape[-1] != 3 or frames_THWC.dtype != np.uint8:
        raise ValueError(f"write_video expects uint8 frames (T, H, W, 3), got {frames_THWC.dtype} {frames_THWC.shape}")
    if isinstance(target, (str, Path)):
        with atomic_path(target) as tmp, open(tmp, "wb") as f:
            _encode(f, frames_THWC, fps, codec, pix_fmt, options, threads)
    else:
        _encode(target, frames_THWC, fps, codec, pix_fmt, options, threads)


def _encode(
    f: BinaryIO, frames_THWC: np.ndarray, fps: float, codec: str, pix_fmt: str, options: Mapping[str, str] | None,
    threads: int | None,
) -> None:  # fmt: skip
    import av

    with av.open(f, mode="w", format="mp4") as container:
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = frames_THWC.shape[2], frames_THWC.shape[1], pix_fmt
        if options:
            stream.options = dict(options)
        if threads is not None:
            stream.codec_context.thread_count = threads
        for frame_HWC in frames_THWC:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame_HWC), format="rgb24")))
        container.mux(stream.encode(None))
