"""Synthetic sources in the exact real layouts (writers live in data_prep.testing, shared with the demo)."""

from __future__ import annotations

import pytest

from data_prep.testing import write_libero_hdf5


@pytest.fixture
def libero_src(tmp_path):
    """Two LIBERO task files of two 12-frame demos each, in a suite sub-directory."""
    src = tmp_path / "src"
    write_libero_hdf5(
        src / "libero_goal" / "open_the_drawer_demo.hdf5",
        n_demos=2,
        T=12,
        image_size=16,
        instruction="open the middle drawer",
        seed=1,
    )
    write_libero_hdf5(
        src / "libero_goal" / "push_the_plate_demo.hdf5",
        n_demos=2,
        T=10,
        image_size=16,
        instruction="push the plate to the front",
        seed=2,
    )
    return src


@pytest.fixture
def converted_root(libero_src, tmp_path):
    """``libero_src`` converted: four one-episode shards."""
    from data_prep.libero_hdf5 import LiberoHDF5Source
    from data_prep.shards import write_dataset

    out = tmp_path / "root"
    write_dataset(LiberoHDF5Source(libero_src), out, shard_size=1)
    return out
