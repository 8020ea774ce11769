"""Datamodules: cached vs online agreement, exactly-once sharding, resampled epochs, errors."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest
import torch

from data_prep.testing import flip_bit, relist_shard, write_foreign_tar
from vjepa_wam.core import constants as K
from vjepa_wam.data.datamodules import JointDataModule, PretrainDataModule
from vjepa_wam.data.shards import ShardError
from vjepa_wam.encoders import build_encoder

STRIDE, T = 4, 24  # as prepared by conftest.tiny_root


def _all_ids(root):
    manifest = json.loads((root / "manifest.json").read_text())
    return {f"{e}/{t}" for s in manifest["shards"] for e in s["episode_ids"] for t in range(0, T, STRIDE)}


def _by_id(loader):
    samples = {}
    for batch in loader:
        for i, sid in enumerate(batch[K.SAMPLE_ID]):
            assert sid not in samples, f"{sid} seen twice"
            samples[sid] = {k: v[i] for k, v in batch.items()}
    return samples


def test_cached_and_online_yield_the_same_samples(tiny_root, dm_kwargs):
    cached = _by_id(JointDataModule(latents="cached", **dm_kwargs).train_dataloader())
    online = _by_id(JointDataModule(latents="online", **dm_kwargs).train_dataloader())
    assert set(cached) == set(online) == _all_ids(tiny_root)
    encoder = build_encoder("vjepa2_1_tiny")
    sid = sorted(online)[5]
    a, b = cached[sid], online[sid]
    assert b[K.VIDEO].shape == (2, 10, 3, 32, 32) and b[K.VIDEO].dtype == torch.uint8
    for key in (K.STATE, K.ACTIONS, K.ACTION_MASK, K.TEXT_TOKENS, K.TEXT_MASK):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert a[K.INSTRUCTION] == b[K.INSTRUCTION] and a[K.STATE].abs().max() <= 1.0
    ctx = encoder.encode_context(b[K.VIDEO][None], 1)[0]
    tgt = encoder.encode_targets(b[K.VIDEO][None], 1)[0]
    assert a[K.CONTEXT_LATENTS].dtype == torch.bfloat16 and a[K.CONTEXT_LATENTS].shape == ctx.shape == (128, 64)
    torch.testing.assert_close(a[K.CONTEXT_LATENTS].float(), ctx, rtol=1e-2, atol=1e-2)  # bf16 storage
    torch.testing.assert_close(a[K.TARGET_LATENTS].float(), tgt, rtol=1e-2, atol=2e-2)
    last = min(s for s in online if s.endswith(f"/{T - STRIDE}"))  # t=20, chunk 8: 4 valid steps
    assert online[last][K.ACTION_MASK].all(-1).tolist() == [True] * 4 + [False] * 4


@pytest.mark.parametrize("mode", ["cached", "online"])
def test_two_ranks_two_workers_see_every_sample_exactly_once(tiny_root, dm_kwargs, mode):
    dm = JointDataModule(latents=mode, **(dm_kwargs | {"num_workers": 2, "shuffle_buffer": 5}))
    seen = []
    for rank in range(2):
        for batch in dm.dataloader("train", rank=rank, world_size=2):
            seen += batch[K.SAMPLE_ID]
    assert len(seen) == len(set(seen)) and set(seen) == _all_ids(tiny_root)


def _episode_order(sample_ids):
    order = []
    for sid in sample_ids:
        episode = sid.rsplit("/", 1)[0]
        if episode not in order:
            order.append(episode)
    return order


def test_finite_training_epochs_permute_the_shards_and_still_see_every_sample_once(tiny_root, dm_kwargs):
    kwargs = dm_kwargs | {"shuffle_buffer": 0, "val_fraction": 0.0}
    loaders = [JointDataModule(latents="cached", **kwargs).dataloader("train", rank=r, world_size=2) for r in range(2)]
    orders = []
    for _ in range(3):  # epochs 1-3
        per_rank = [[sid for batch in loader for sid in batch[K.SAMPLE_ID]] for loader in loaders]
        seen = per_rank[0] + per_rank[1]
        assert len(seen) == len(set(seen)) and set(seen) == _all_ids(tiny_root)
        orders.append(_episode_order(per_rank[0]))
    assert len({tuple(o) for o in orders}) > 1, orders  # manifest order in every epoch: not permuted
    again = JointDataModule(latents="cached", **kwargs).dataloader("train", rank=0, world_size=2)
    assert _episode_order(sid for batch in again for sid in batch[K.SAMPLE_ID]) == orders[0]  # seeded
    val = JointDataModule(latents="cached", **(kwargs | {"val_fraction": 0.5})).dataloader("val")
    epochs = [_episode_order(sid for batch in val for sid in batch[K.SAMPLE_ID]) for _ in range(2)]
    assert epochs[0] == epochs[1]  # validation keeps manifest order


@pytest.mark.parametrize("extra", [{}, {"samples_per_epoch": 20}], ids=["finite", "resampled"])
def test_a_worker_and_a_resumed_loader_see_the_in_process_epochs(dm_kwargs, extra):
    kwargs = dm_kwargs | {"shuffle_buffer": 6} | extra

    def epochs(loader, n=3):
        return [[sid for batch in loader for sid in batch[K.SAMPLE_ID]] for _ in range(n)]

    in_process = epochs(JointDataModule(latents="cached", **kwargs).dataloader("train"))
    assert in_process[1] != in_process[2]
    worker = epochs(JointDataModule(latents="cached", **(kwargs | {"num_workers": 1})).dataloader("train"))
    assert worker == in_process
    resumed = JointDataModule(latents="cached", **kwargs).dataloader("train")
    resumed.resume(3, 0)  # a fresh process resuming at epoch 3 (EpochLoader counts epochs from 1)
    assert epochs(resumed, 1) == in_process[2:]


def test_resampled_epochs_equal_per_rank_and_seeded(dm_kwargs):
    kwargs = dm_kwargs | {"samples_per_epoch": 20, "shuffle_buffer": 6}
    dm = JointDataModule(latents="cached", **kwargs)
    loaders = [dm.dataloader("train", rank=r, world_size=2) for r in range(2)]
    epochs = [[[b[K.SAMPLE_ID] for b in loader] for _ in range(2)] for loader in loaders]
    assert [len(e) for rank in epochs for e in rank] == [3, 3, 3, 3]  # ceil(20 / (2 ranks * 4))
    assert len(loaders[0]) == 3
    assert epochs[0][0] != epochs[0][1] and epochs[0][0] != epochs[1][0]
    again = JointDataModule(latents="cached", **kwargs).dataloader("train", rank=0, world_size=2)
    assert [b[K.SAMPLE_ID] for b in again] == epochs[0][0]
    other = JointDataModule(latents="cached", **(kwargs | {"seed": 4})).dataloader("train", rank=0, world_size=2)
    assert [b[K.SAMPLE_ID] for b in other] != epochs[0][0]


def test_validation_split_is_disjoint(tiny_root, dm_kwargs):
    dm = JointDataModule(latents="cached", val_fraction=0.4, **dm_kwargs)
    train = set(_by_id(dm.train_dataloader()))
    val = set(_by_id(dm.val_dataloader()))
    assert train and val and not train & val and train | val == _all_ids(tiny_root)
    assert {s.rsplit("/", 1)[0] for s in train}.isdisjoint({s.rsplit("/", 1)[0] for s in val})


def test_pretraining_batches_have_no_actions(dm_kwargs):
    batch = next(iter(PretrainDataModule(latents="online", augment=True, **dm_kwargs).train_dataloader()))
    assert K.ACTIONS not in batch and K.ACTION_MASK not in batch and batch[K.VIDEO].shape[1:] == (2, 10, 3, 32, 32)
    plain = next(iter(PretrainDataModule(latents="online", **dm_kwargs).train_dataloader()))
    assert plain[K.SAMPLE_ID] == batch[K.SAMPLE_ID] and (plain[K.VIDEO] != batch[K.VIDEO]).any()


def test_facts_and_env_root(tiny_root, dm_kwargs, monkeypatch):
    monkeypatch.setenv("VJEPA_WAM_DATA", str(tiny_root.parent))
    dm = JointDataModule(**(dm_kwargs | {"root": "${VJEPA_WAM_DATA}/root"}))
    assert (dm.views, dm.state_dim, dm.action_dim, dm.text_dim) == (["agentview", "wrist"], 8, 7, 32)
    assert dm.normalizer.mode == "quantile" and dm.stats["frames"] == 6 * T
    with pytest.raises(ValueError, match="NOT_SET_VAR"):
        JointDataModule(**(dm_kwargs | {"root": "${NOT_SET_VAR}/x"}))
    with pytest.raises(ValueError, match="views \\['front'\\] not stored"):
        _ = JointDataModule(**(dm_kwargs | {"wam": replace(dm_kwargs["wam"], views=["front"])})).views


def test_encoder_and_geometry_mismatch_name_both(dm_kwargs):
    wam = dm_kwargs["wam"]
    with pytest.raises(ValueError, match="wam.encoder 'vjepa2_tiny'.*caches found were built by.*vjepa2_1_tiny"):
        JointDataModule(**(dm_kwargs | {"wam": replace(wam, encoder="vjepa2_tiny")})).train_dataloader()
    with pytest.raises(FileNotFoundError, match="model.init_args.wam.encoder_weights: weights 'ckpt.pt': no such file"):
        JointDataModule(**(dm_kwargs | {"wam": replace(wam, encoder_weights="ckpt.pt")})).train_dataloader()
    with pytest.raises(ValueError, match="model.init_args.wam.chunk 16 is longer than the cached chunk 8"):
        JointDataModule(**(dm_kwargs | {"wam": replace(wam, chunk=16)})).train_dataloader()
    with pytest.raises(ValueError, match="data.init_args.decision_stride 2 is not a multiple of the cached 4"):
        JointDataModule(**(dm_kwargs | {"decision_stride": 2})).train_dataloader()


def _shard_ids(root, index):
    manifest = json.loads((root / "manifest.json").read_text())
    return {f"{e}/{t}" for e in manifest["shards"][index]["episode_ids"] for t in range(0, T, STRIDE)}


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize("damage", [_truncate, lambda path: flip_bit(path, 0.6)], ids=["truncated", "bit-flip"])
@pytest.mark.parametrize(
    "mode, pattern", [("cached", "latents/*/shards/latents-000002.tar"), ("online", "shards/episodes-000002.tar")]
)
def test_a_damaged_shard_raises_naming_it_or_is_skipped_whole(tiny_root, dm_kwargs, tmp_path, mode, pattern, damage):
    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    shard = next(root.glob(pattern))
    damage(shard)  # a bit flip keeps the size: only the checksum can tell
    kwargs = dm_kwargs | {"root": str(root), "latents": mode}
    with pytest.raises(ShardError, match=rf"shard {shard}( is corrupted: its sha256 is \w+\.\.\. but the manifest|: )"):
        list(JointDataModule(**kwargs).train_dataloader())
    with pytest.warns(UserWarning, match=rf"shard {shard} is corrupted: .*\(skipped\)"):
        ids = set(_by_id(JointDataModule(**kwargs, skip_corrupt_shards=True).train_dataloader()))
    assert ids == _all_ids(tiny_root) - _shard_ids(tiny_root, 2)  # skipped whole, before its first record


@pytest.mark.parametrize("mode", ["cached", "online"])
def test_a_foreign_tar_among_the_shards_names_the_file_and_what_is_missing(tiny_root, dm_kwargs, tmp_path, mode):
    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    directory = next((root / "latents").iterdir()) if mode == "cached" else root
    name = "latents-000001.tar" if mode == "cached" else "episodes-000001.tar"
    write_foreign_tar(directory / "shards" / name)
    relist_shard(directory, f"shards/{name}")
    with pytest.raises(ShardError, match=rf"shard {directory / 'shards' / name}: record 'readme' has no meta.json"):
        list(JointDataModule(**(dm_kwargs | {"root": str(root), "latents": mode})).train_dataloader())
