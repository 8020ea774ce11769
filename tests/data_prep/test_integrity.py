"""Shard checksums in every prep command, foreign and garbled tars, and conversions that fail and are re-run."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import h5py
import numpy as np
import pytest

from data_prep.cli import main
from data_prep.libero_hdf5 import LiberoHDF5Source
from data_prep.shards import write_dataset
from data_prep.testing import flip_bit, relist_shard, write_foreign_tar, write_model_config
from vjepa_wam.data.shards import iter_episodes


@pytest.fixture
def root(libero_src, tmp_path):
    out = tmp_path / "root"
    write_dataset(LiberoHDF5Source(libero_src), out, shard_size=1)  # 4 shards of one episode
    return out


def test_a_bit_flip_makes_stats_fail_naming_the_shard(root, capsys):
    shard = root / "shards" / "episodes-000002.tar"
    flip_bit(shard)
    assert main(["stats", "--root", str(root)]) == 1
    err = capsys.readouterr().err
    assert f"shard {shard} is corrupted: its sha256 is" in err and "but the manifest lists" in err
    assert "--skip-corrupt-shards" in err and "Traceback" not in err and not (root / "stats.json").exists()
    assert main(["stats", "--root", str(root), "--skip-corrupt-shards"]) == 0
    stats = json.loads((root / "stats.json").read_text())
    assert stats["skipped_shards"] == ["shards/episodes-000002.tar"] and stats["episodes"] == 3
    assert "3 episodes (1 corrupt shards skipped)" in capsys.readouterr().out


def test_a_bit_flip_makes_latents_fail_and_a_skipped_shard_is_encoded_once_intact(root, capsys, tmp_path):
    config = write_model_config(tmp_path / "model.yaml", encoder="vjepa2_1_tiny", chunk=4)
    args = ["latents", "--root", str(root), "--config", str(config), "--device", "cpu", "--stride", "3",
            "--num-workers", "1"]
    shard = root / "shards" / "episodes-000001.tar"
    intact = shard.read_bytes()
    flip_bit(shard, 0.7)
    assert main(args) == 1
    err = capsys.readouterr().err
    assert f"vjepa-wam-prep latents: error: shard {shard} is corrupted" in err and "Traceback" not in err
    assert main([*args, "--skip-corrupt-shards"]) == 0
    (cache,) = (root / "latents").iterdir()
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["skipped_shards"] == ["shards/episodes-000001.tar"] and len(manifest["shards"]) == 3
    shard.write_bytes(intact)
    assert main(args) == 0
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["skipped_shards"] == [] and [s["source"] for s in manifest["shards"]] == [
        f"shards/episodes-{i:06d}.tar" for i in range(4)
    ]
    assert manifest["samples"] == 4 + 4 + 4 + 4  # 12- and 10-frame episodes, a decision every 3 frames


@pytest.mark.parametrize("command", ["stats", "latents"])
def test_a_foreign_tar_names_the_file_and_what_is_missing(root, capsys, command, tmp_path):
    config = write_model_config(tmp_path / "model.yaml", encoder="vjepa2_1_tiny")
    args = {"stats": ["stats"], "latents": ["latents", "--config", str(config), "--device", "cpu"]}[command]
    shard = root / "shards" / "episodes-000003.tar"
    write_foreign_tar(shard)
    relist_shard(root, "shards/episodes-000003.tar")
    assert main([*args, "--root", str(root)]) == 1
    err = capsys.readouterr().err
    assert f"shard {shard}: record 'readme' has no meta.json, actions.npy, state.npy (its members: readme.txt)" in err
    assert "not a shard written by vjepa-wam-prep" in err and "matches the manifest's sha256" in err
    assert "Traceback" not in err and "KeyError" not in err


def test_a_garbled_or_unlisted_tar_names_the_file(root, capsys):
    shard = root / "shards" / "episodes-000000.tar"
    shard.write_bytes(np.random.default_rng(0).bytes(4096))
    assert main(["stats", "--root", str(root)]) == 1
    err = capsys.readouterr().err
    assert f"corrupted or truncated shard {shard}: ReadError" in err and "also fails the manifest's sha256" in err
    shard.unlink()
    assert main(["stats", "--root", str(root)]) == 1
    assert f"shard {shard} (listed in the manifest) does not exist" in capsys.readouterr().err
    (root / "manifest.json").write_text(json.dumps({"format": "something/else", "shards": []}))
    assert main(["stats", "--root", str(root)]) == 1
    assert "manifest.json: format 'something/else', expected 'vjepa_wam.episodes/1'" in capsys.readouterr().err


def _tree(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _set_nan(path, demo="demo_1", frame=5):
    with h5py.File(path, "r+") as f:
        actions = f[f"data/{demo}/actions"][()]
        actions[frame, 2] = np.nan
        f[f"data/{demo}/actions"][...] = actions


def test_a_failed_conversion_leaves_nothing_behind_and_reruns_without_the_bad_file(libero_src, tmp_path, capsys):
    bad = libero_src / "libero_goal" / "push_the_plate_demo.hdf5"
    _set_nan(bad)
    out = tmp_path / "out"
    argv = ["libero-hdf5", "--src", str(libero_src), "--out", str(out)]
    assert main(argv) == 1  # one shard of 16: nothing finished
    err = capsys.readouterr().err
    assert "push_the_plate_demo.hdf5: episode libero_goal__push_the_plate_demo__demo_1: key 'data/demo_1/actions'" \
        in err
    assert "non-finite value nan at row 5" in err
    assert sorted(p.name for p in (out / "shards").iterdir()) == []  # no *.tar.tmp, no order.json
    bad.rename(tmp_path / "removed.hdf5")
    assert main(argv) == 0
    clean = tmp_path / "clean"
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(clean)]) == 0
    assert _tree(out) == _tree(clean) and json.loads((out / "manifest.json").read_text())["episodes"] == 2


def test_a_conversion_that_failed_after_finished_shards_reruns_fixed_or_without_the_file(libero_src, tmp_path):
    bad = libero_src / "libero_goal" / "push_the_plate_demo.hdf5"
    original = bad.read_bytes()
    _set_nan(bad)
    fixed_out, removed_out = tmp_path / "fixed", tmp_path / "removed"
    for out in (fixed_out, removed_out):
        with pytest.raises(ValueError, match="non-finite"):
            write_dataset(LiberoHDF5Source(libero_src), out, shard_size=1)  # shards 0-2 finished, 3 failed
        assert sorted(p.name for p in (out / "shards").glob("*.tar")) == [f"episodes-{i:06d}.tar" for i in range(3)]
        assert not list(out.glob("shards/*.tmp")) and (out / "shards" / "order.json").is_file()
    bad.write_bytes(original)  # fixed in place: the finished shards of the other file are kept
    kept = (fixed_out / "shards" / "episodes-000000.tar").stat().st_mtime_ns
    write_dataset(LiberoHDF5Source(libero_src), fixed_out, shard_size=1)
    write_dataset(LiberoHDF5Source(libero_src), tmp_path / "clean", shard_size=1)
    assert _tree(fixed_out) == _tree(tmp_path / "clean")
    assert (fixed_out / "shards" / "episodes-000000.tar").stat().st_mtime_ns == kept
    bad.unlink()  # removed: the other episode list replaces the unfinished conversion
    write_dataset(LiberoHDF5Source(libero_src), removed_out, shard_size=1)
    write_dataset(LiberoHDF5Source(libero_src), tmp_path / "clean2", shard_size=1)
    assert _tree(removed_out) == _tree(tmp_path / "clean2")
    assert [i for s in json.loads((removed_out / "manifest.json").read_text())["shards"] for i in s["episode_ids"]] == [
        "libero_goal__open_the_drawer_demo__demo_0", "libero_goal__open_the_drawer_demo__demo_1"]


def test_a_rerun_rewrites_shards_that_fail_their_checksum_or_whose_sources_changed(libero_src, root, capsys):
    clean = _tree(root)
    flip_bit(root / "shards" / "episodes-000001.tar")
    write_dataset(LiberoHDF5Source(libero_src), root, shard_size=1)
    assert _tree(root) == clean and "episodes-000001.tar: it fails its summary's sha256" in capsys.readouterr().err
    path = libero_src / "libero_goal" / "open_the_drawer_demo.hdf5"
    with h5py.File(path, "r+") as f:
        f["data/demo_0/actions"][0, 0] = 0.25
    write_dataset(LiberoHDF5Source(libero_src), root, shard_size=1)
    err = capsys.readouterr().err
    assert "episodes-000000.tar: its source files changed (libero_goal/open_the_drawer_demo.hdf5)" in err
    assert "episodes-000001.tar" in err and "episodes-000002.tar" not in err  # both demos of that file, only them
    ep = next(iter(iter_episodes(root)))
    assert ep.actions[0, 0] == np.float32(0.25)


def test_records_a_reader_drops_are_hashed_too(root):
    from vjepa_wam.data.shards import ShardError, iter_records, load_manifest, sha256_file

    shard = load_manifest(root)["shards"][0]
    path = root / shard["path"]
    assert sha256_file(path) == shard["sha256"]
    drop_all = lambda meta: False  # noqa: E731 - a validation split that holds none of this shard's episodes
    assert list(iter_records(path, drop_all, shard["episodes"], shard["sha256"])) == []
    kept = list(iter_records(path, None, shard["episodes"], shard["sha256"]))
    assert [k for k, _ in kept] == shard["episode_ids"] and len(kept[0][1]) == 5  # meta, actions, state, 2 views
    flip_bit(path, 0.9)  # inside a view's frames: a member the dropping reader never decodes
    with pytest.raises(ShardError, match="is corrupted: its sha256"):
        list(iter_records(path, drop_all, shard["episodes"], shard["sha256"]))


@pytest.mark.integration
@pytest.mark.golden
def test_the_bad_input_table_in_the_docs_is_what_the_cases_print(tmp_path):
    repo = Path(__file__).resolve().parents[2]
    cases = runpy.run_path(str(repo / "docs" / "integrity_cases.py"))
    doc = (repo / "docs" / "integrity.md").read_text()
    listed = doc[doc.index(cases["BEGIN"]) + len(cases["BEGIN"]) : doc.index(cases["END"])].strip()
    assert cases["table"](tmp_path, cases["Cases"](tmp_path).rows()) == listed  # else: integrity_cases.py --write
