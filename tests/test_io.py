"""Atomic writes and the MP4 writer (vjepa_wam/core/io.py)."""

from __future__ import annotations

import io
import json
import os
import pickle

import numpy as np
import pytest

from vjepa_wam.data.shards import Mp4Codec
from vjepa_wam.core.io import (
    append_jsonl,
    atomic_path,
    save_torch_atomic,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
    write_video,
)


def test_json_is_sorted_and_newline_terminated_and_replaces_the_old_file(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    write_json_atomic(path, {"b": 1, "a": [1, 2]})
    assert path.read_text() == '{\n "a": [\n  1,\n  2\n ],\n "b": 1\n}\n'
    write_json_atomic(path, {"b": 1, "a": 2}, indent=2, sort_keys=False)
    assert path.read_text() == json.dumps({"b": 1, "a": 2}, indent=2) + "\n"
    assert write_bytes_atomic(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert write_text_atomic(tmp_path / "c.txt", "x").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.bin", "c.txt"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("complete")
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        assert tmp.parent == tmp_path and tmp.name == f"a.txt.{os.getpid()}.tmp"
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "complete" and sorted(tmp_path.iterdir()) == [path]
    with pytest.raises(TypeError):
        write_json_atomic(path, {"not serializable": object()})
    assert path.read_text() == "complete" and sorted(tmp_path.iterdir()) == [path]


def test_torch_save_is_atomic_and_creates_its_folder(tmp_path):
    import torch

    path = tmp_path / "deep" / "entry.pt"
    assert save_torch_atomic({"w": torch.arange(3)}, path) == path
    assert torch.equal(torch.load(path, weights_only=True)["w"], torch.arange(3))
    # a local lambda does not pickle (PicklingError or AttributeError by Python version): the old file stays
    with pytest.raises((pickle.PicklingError, AttributeError)):
        save_torch_atomic({"f": lambda: 0}, path)
    assert torch.equal(torch.load(path, weights_only=True)["w"], torch.arange(3))
    assert sorted(p.name for p in path.parent.iterdir()) == ["entry.pt"]


def test_appended_records_are_one_sorted_line_each(tmp_path):
    path = tmp_path / "log.jsonl"
    append_jsonl(path, {"b": 1, "a": 0})
    append_jsonl(path, {"c": [1]})
    assert path.read_text() == '{"a": 0, "b": 1}\n{"c": [1]}\n'


def test_video_to_a_path_and_to_memory_decode_to_the_frames(tmp_path):
    import av

    frames = np.zeros((4, 16, 24, 3), dtype=np.uint8)
    frames[:, :, :12] = 200
    frames[np.arange(4), np.arange(4) * 2] = 50  # a moving row: frames differ
    write_video(tmp_path / "v.mp4", frames, 20, options={"crf": "0"})
    with av.open(str(tmp_path / "v.mp4")) as container:
        stream = container.streams.video[0]
        assert (stream.average_rate, stream.width, stream.height) == (20, 24, 16)
        decoded = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    assert decoded.shape == frames.shape and np.abs(decoded.astype(int) - frames).mean() < 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]
    buf = io.BytesIO()
    write_video(buf, frames, 20, "libx264", "yuv444p", {"crf": "18", "threads": "1", "g": "4"}, threads=1)
    assert buf.getvalue() == Mp4Codec().encode(frames)  # the episode-shard codec is this writer
    np.testing.assert_allclose(Mp4Codec().decode(buf.getvalue()), frames, atol=12)
    with pytest.raises(ValueError, match="uint8 frames"):
        write_video(tmp_path / "bad.mp4", frames.astype(np.float32), 20)
