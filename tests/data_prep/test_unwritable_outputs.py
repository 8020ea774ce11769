"""An output that cannot be written is one line naming the path and the reason, before any work where it can be."""

from __future__ import annotations

import errno
import os
import tempfile

import pytest

import vjepa_wam.core.io
from data_prep.cli import main


def _tree(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("under", [False, True])
def test_an_out_that_is_a_regular_file_is_refused_up_front(libero_src, tmp_path, capsys, under):
    blocker = tmp_path / "taken"
    blocker.write_text("not a directory")
    out = blocker / "sub" if under else blocker
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    assert f"--out {out} " in err and "a regular file, not a directory: choose another --out" in err
    assert blocker.read_text() == "not a directory"


def test_a_read_only_out_is_refused_up_front(libero_src, tmp_path, capsys, monkeypatch):
    """The probe file is what fails on a read-only mount (root ignores permission bits, so it is simulated)."""
    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    out = tmp_path / "ro" / "out"
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"vjepa-wam-prep libero-hdf5: error: --out {out}: cannot write: read-only file system: choose "
                   "another --out or fix its permissions")
    assert not (tmp_path / "ro").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a mode-555 directory")
def test_a_directory_without_write_permission_is_refused_up_front(libero_src, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(locked / "out")]) == 1
    assert "cannot write: no write permission" in capsys.readouterr().err


def test_a_full_disk_mid_conversion_is_one_line_and_the_rerun_resumes_byte_identically(libero_src, tmp_path, capsys,
                                                                                        monkeypatch):
    clean = tmp_path / "clean"
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(clean), "--shard-size", "1"]) == 0
    real_fsync, calls = os.fsync, []

    def fills_up(fd):  # the third file written hits a full disk
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(vjepa_wam.core.io.os, "fsync", fills_up)
    out = tmp_path / "out"
    argv = ["libero-hdf5", "--src", str(libero_src), "--out", str(out), "--shard-size", "1"]
    capsys.readouterr()
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert err.startswith(f"vjepa-wam-prep libero-hdf5: error: --out {out}: cannot write: no space left on the device")
    assert err.endswith("MB free): free space and run the same command again (it resumes where it stopped)")
    assert not list(out.rglob("*.tmp"))
    monkeypatch.setattr(vjepa_wam.core.io.os, "fsync", real_fsync)
    assert main(argv) == 0
    assert _tree(out) == _tree(clean)
