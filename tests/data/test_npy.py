"""The shard reader's ``npy_load`` returns exactly what ``np.load`` returns, for every header it meets."""

import io

import numpy as np
import pytest

from vjepa_wam.data.shards import npy_bytes, npy_load


def _np_load(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


ARRAYS = [
    np.arange(16 * 7, dtype=np.float32).reshape(16, 7),
    np.arange(16 * 7).reshape(16, 7) % 3 == 0,
    np.float32(3.5) * np.ones((), np.float32),  # 0-d
    np.arange(8, dtype=np.float64)[::-1].copy(),
    np.arange(2 * 3 * 4, dtype=np.uint16).reshape(2, 3, 4),
    np.arange(6, dtype=">i4"),  # big-endian
    np.zeros((0, 5), np.float32),  # empty
    np.arange(12, dtype=np.int8).reshape(3, 4),
]


@pytest.mark.parametrize("array", ARRAYS, ids=lambda a: f"{a.dtype.str}{a.shape}")
def test_same_array_as_np_load(array):
    data = npy_bytes(array)
    for _ in range(2):  # the first call parses the header, the second reads it from the cache
        got, want = npy_load(data), _np_load(data)
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
        assert got.flags.writeable and got.flags.c_contiguous
    got[...] = 0  # a fresh array: writing it leaves the member's bytes alone
    np.testing.assert_array_equal(npy_load(data), array)


def test_fortran_order_and_format_version_2_read_as_np_load_reads_them():
    fortran = np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3))
    buf = io.BytesIO()
    np.lib.format.write_array(buf, fortran, version=(1, 0))
    np.testing.assert_array_equal(npy_load(buf.getvalue()), fortran)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.arange(5, dtype=np.float32), version=(2, 0))
    np.testing.assert_array_equal(npy_load(buf.getvalue()), np.arange(5, dtype=np.float32))


@pytest.mark.parametrize("cut", [3, 20, -4])
def test_truncated_or_foreign_bytes_raise_like_np_load(cut):
    data = npy_bytes(np.arange(10, dtype=np.float32))
    with pytest.raises(ValueError):
        npy_load(data[:cut])
    with pytest.raises(ValueError):
        npy_load(b"not an npy member at all")
