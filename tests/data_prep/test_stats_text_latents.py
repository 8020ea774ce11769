"""stats, text and latents commands: values, identities, precisions, resumable latent shards."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from data_prep.cli import build_parser, main
from data_prep.latents import write_latents
from data_prep.libero_hdf5 import LiberoHDF5Source
from data_prep.shards import write_dataset
from vjepa_wam.data import latent_cache as lc
from vjepa_wam.data.samples import SampleSpec
from vjepa_wam.data.shards import iter_episodes, iter_records
from vjepa_wam.models.config import WAMConfig
from vjepa_wam.text import build_text_encoder


@pytest.fixture
def root(libero_src, tmp_path):
    out = tmp_path / "root"
    write_dataset(LiberoHDF5Source(libero_src), out, shard_size=1)
    return out


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    text = capsys.readouterr().out
    for command in ("libero-hdf5", "lerobot", "stats", "text", "latents"):
        assert command in text


def test_stats_match_numpy(root):
    assert main(["stats", "--root", str(root)]) == 0
    stats = json.loads((root / "stats.json").read_text())
    episodes = list(iter_episodes(root))
    actions = np.concatenate([e.actions for e in episodes]).astype(np.float64)
    state = np.concatenate([e.state for e in episodes]).astype(np.float64)
    assert stats["frames"] == 44 and stats["episodes"] == 4
    np.testing.assert_allclose(stats["actions"]["q99"], np.quantile(actions, 0.99, axis=0))
    np.testing.assert_allclose(stats["state"]["q01"], np.quantile(state, 0.01, axis=0))
    np.testing.assert_allclose(stats["state"]["std"], state.std(0))
    for key in ("mean", "min", "max"):
        assert len(stats["actions"][key]) == 7 and len(stats["state"][key]) == 8


def test_text_cache_holds_each_prompt_once(root):
    assert main(["text", "--root", str(root), "--text-encoder", "tiny_text", "--device", "cpu"]) == 0
    cache = lc.TextTokenCache(root / "text" / "tiny_text")
    assert sorted(cache.prompts) == ["open the middle drawer", "push the plate to the front"]
    assert cache.identity["name"] == "tiny_text" and cache.dim == 32
    tokens, mask = build_text_encoder("tiny_text").encode(["push the plate to the front"])
    expected = tokens[0][mask[0]]
    got = cache.lookup("push the plate to the front")
    assert got.shape == expected.shape
    torch.testing.assert_close(got.float(), expected, rtol=1e-2, atol=1e-2)
    with pytest.raises(KeyError, match="not in the text cache"):
        cache.lookup("unknown prompt")


def _decoded(directory, precision):
    codec = lc.latent_codec(precision)
    out = {}
    for shard in sorted((directory / "shards").glob("*.tar")):
        for _, parts in iter_records(shard):
            meta = json.loads(parts["meta.json"])
            out[meta["sample_id"]] = codec.decode(parts[lc.TARGET], meta["scales"]["target"]).float()
    return out


def test_latents_manifest_resume_and_precisions(root):
    spec = SampleSpec(chunk=4, decision_stride=3)
    directory = write_latents(root, "vjepa2_1_tiny", device="cpu", spec=spec, batch_size=3, num_workers=2)
    manifest = lc.load_latent_manifest(directory)
    assert directory.name == f"vjepa2_1_tiny-{manifest['encoder']['key']}-bf16"
    assert manifest["encoder"]["name"] == "vjepa2_1_tiny" and manifest["views"] == ["agentview", "wrist"]
    assert manifest["samples"] == 2 * 4 + 2 * 4 and manifest["shapes"] == {"context": [128, 64], "target": [512, 64]}
    reference = _decoded(directory, "bf16")

    kept = directory / "shards" / "latents-000000.tar"
    mtime = kept.stat().st_mtime_ns
    (directory / "shards" / "latents-000003.tar").unlink()  # an interrupted run: shard 3 never finished
    (directory / "shards" / "latents-000003.tar.tmp").write_bytes(b"partial")
    write_latents(root, "vjepa2_1_tiny", device="cpu", spec=spec, batch_size=2)
    assert kept.stat().st_mtime_ns == mtime and not list(directory.glob("shards/*.tmp"))
    resumed = _decoded(directory, "bf16")
    assert resumed.keys() == reference.keys()
    for sid in reference:
        torch.testing.assert_close(resumed[sid], reference[sid], rtol=1e-2, atol=1e-2)

    # a resume with another sample geometry is refused and leaves the cache as it was
    before = (directory / "manifest.json").read_bytes()
    for other in (
        SampleSpec(chunk=4, decision_stride=3, clip_offsets=(-4, 0, 4, 8)),
        SampleSpec(chunk=8, decision_stride=3),
    ):
        with pytest.raises(ValueError, match=r"another geometry .*(clip_offsets|chunk): cached"):
            write_latents(root, "vjepa2_1_tiny", device="cpu", spec=other)
    with pytest.raises(ValueError, match=r"views: cached \['agentview', 'wrist'\] vs requested \['agentview'\]"):
        write_latents(root, "vjepa2_1_tiny", device="cpu", spec=spec, views=["agentview"])
    assert (directory / "manifest.json").read_bytes() == before and kept.stat().st_mtime_ns == mtime
    (directory / "geometry.json").unlink()  # a cache from before geometry.json: its manifest is checked instead
    with pytest.raises(ValueError, match="another geometry"):
        write_latents(root, "vjepa2_1_tiny", device="cpu", spec=SampleSpec(chunk=8, decision_stride=3))

    sizes = {"bf16": manifest["bytes_per_sample"]}
    for precision, tol in (("fp16", 1e-2), ("fp8", 0.15)):  # against the bf16 reference
        d = write_latents(root, "vjepa2_1_tiny", precision=precision, device="cpu", spec=spec)
        sizes[precision] = lc.load_latent_manifest(d)["bytes_per_sample"]
        for sid, x in _decoded(d, precision).items():
            assert (x - reference[sid]).abs().max() < tol * max(1.0, reference[sid].abs().max())
    assert sizes["fp8"] < sizes["fp16"] <= sizes["bf16"] * 1.01


def test_lerobot_v30_end_to_end_to_batches_in_both_modes(tmp_path):
    from data_prep.testing import LeRobotSpec, write_lerobot_dataset, write_model_config
    from vjepa_wam.core import constants as K
    from vjepa_wam.data.datamodules import JointDataModule

    src = write_lerobot_dataset(tmp_path / "src", LeRobotSpec(version="v3.0", n_episodes=3, T=[10, 12, 9], codec="av1"))
    root = str(tmp_path / "root")
    assert main(["lerobot", "--src", str(src), "--out", root, "--preset", "libero", "--shard-size", "1"]) == 0
    assert main(["stats", "--root", root]) == 0
    assert main(["text", "--root", root, "--text-encoder", "tiny_text", "--device", "cpu"]) == 0
    wam = WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=4)
    config = write_model_config(tmp_path / "model.yaml", **wam.to_dict())  # the run's model: the cache follows it
    assert main(["latents", "--root", root, "--config", str(config), "--stride", "2", "--device", "cpu"]) == 0
    kwargs = {
        "root": root,
        "wam": wam,
        "decision_stride": 2,
        "batch_size": 3,
        "num_workers": 0,
        "shuffle_buffer": 0,
    }
    ids = {
        mode: [s for b in JointDataModule(latents=mode, **kwargs).train_dataloader() for s in b[K.SAMPLE_ID]]
        for mode in ("cached", "online")
    }
    assert ids["cached"] == ids["online"] and len(ids["online"]) == 5 + 6 + 5
