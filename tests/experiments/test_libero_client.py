"""The served LIBERO client: openpi's resize_with_pad (by construction, and against openpi-client's own function) and
the requests it sends."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from experiments.libero_client import ServedEpisode, resize_with_pad
from vjepa_wam.policy.request import PolicyRequest, WireKeys


def test_a_wide_image_is_padded_with_zero_rows_where_openpi_puts_them():
    image = np.arange(2 * 4 * 3, dtype=np.uint8).reshape(2, 4, 3) + 1  # no zero pixel: padding is visible
    out = resize_with_pad(image, 4, 4)  # scale 1: the image is pasted as it is
    assert out.shape == (4, 4, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[1:3], image)
    assert not out[0].any() and not out[3].any()


def test_an_odd_padding_puts_the_extra_row_below_and_an_upscale_keeps_a_constant():
    out = resize_with_pad(np.full((3, 8, 3), 9, np.uint8), 8, 8)  # pad 5 rows: int(5 / 2) = 2 above, 3 below
    assert (out[2:5] == 9).all() and not out[:2].any() and not out[5:].any()
    tall = resize_with_pad(np.full((4, 2, 3), 200, np.uint8), 8, 8)  # scale 2: 8 x 4, 2 zero columns each side
    assert (tall[:, 2:6] == 200).all() and not tall[:, :2].any() and not tall[:, 6:].any()


def test_leading_dims_are_kept_and_an_image_of_the_size_is_returned_as_it_is():
    frames = np.random.default_rng(0).integers(0, 256, (2, 3, 5, 7, 3), dtype=np.uint8)
    out = resize_with_pad(frames, 16, 16)
    assert out.shape == (2, 3, 16, 16, 3)
    np.testing.assert_array_equal(out[1, 2], resize_with_pad(frames[1, 2], 16, 16))
    same = frames[0, 0]
    assert resize_with_pad(same, 5, 7) is same


class _Recorder:
    """A PolicyClient stand-in that keeps what it was sent (in openpi's default keys) and answers zeros."""

    def __init__(self) -> None:
        self.sent: list[dict] = []

    def infer(self, request: PolicyRequest) -> dict:
        self.sent.append(request.to_dict(WireKeys(("agentview", "wrist"))))
        return {"actions": np.zeros((32, 7), np.float32)}


def test_each_request_carries_openpi_keys_224_px_frames_its_past_frame_and_its_episode():
    rng = np.random.default_rng(1)
    client = _Recorder()
    act = ServedEpisode(client, 224)
    for _ in range(2):
        frames = {v: rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8) for v in ("agentview", "wrist")}
        request = PolicyRequest(frames, np.arange(8, dtype=np.float32), "pick up the soup", "libero_object/00/003")
        assert act(request).shape == (32, 7)
    first, second = client.sent
    assert {"observation/image", "observation/wrist_image", "observation/image_past", "observation/wrist_image_past",
            "observation/state", "prompt", "episode_id", "reset"} == set(first)
    assert "reset" not in second and second["episode_id"] == "libero_object/00/003"
    np.testing.assert_array_equal(second["observation/image"], resize_with_pad(frames["agentview"][1], 224, 224))
    np.testing.assert_array_equal(second["observation/wrist_image_past"], resize_with_pad(frames["wrist"][0], 224, 224))


@pytest.mark.integration
def test_resize_with_pad_equals_openpi_clients_own(tmp_path, client_python):
    rng = np.random.default_rng(2)
    shapes = [(2, 4), (64, 64), (37, 91), (256, 256), (300, 200)]
    images = {f"i{i}": rng.integers(0, 256, (*s, 3), dtype=np.uint8) for i, s in enumerate(shapes)}
    np.savez(tmp_path / "in.npz", **images)
    script = ("import sys, numpy as np; from openpi_client.image_tools import resize_with_pad; "
              "z = np.load(sys.argv[1]); np.savez(sys.argv[2], **{k: resize_with_pad(z[k], 224, 224) for k in z})")
    subprocess.run([client_python, "-c", script, tmp_path / "in.npz", tmp_path / "out.npz"], check=True, timeout=300)
    with np.load(tmp_path / "out.npz") as theirs:
        for name, image in images.items():
            # both are PIL's bilinear filter on the same integer sizes: equal bit for bit (measured: 0 difference)
            np.testing.assert_array_equal(resize_with_pad(image, 224, 224), theirs[name], err_msg=name)
