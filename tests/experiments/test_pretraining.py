"""Encoder pretraining: the corpus reader and captions, each family's objective, shipped weights, probes, the stage."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.experiments.pretraining_corpus import frames_and_meta, write_corpus
from experiments.pretraining.corpus import ClipStream, caption, load_split
from vjepa_wam.encoders import build_encoder, describe_encoders
from vjepa_wam.encoders.pretrained import load_weights, register_recipe, save_weights
from experiments.pretraining import build_objective
from experiments.pretraining.jepa import hierarchy_layers, tube_mask
from experiments.pretraining.probe import linear_probe


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_corpus(tmp_path_factory.mktemp("corpus"))


def test_the_corpus_reader_checks_shards_and_draws_seeded_clips(corpus, tmp_path):
    episodes = load_split(corpus, "corpus")
    assert len(episodes) == 6 and episodes[0].frames_FHWC.shape == (17, 64, 64, 3)
    stream = iter(ClipStream(episodes, clip_frames=8, clip_stride=2, captions=True, seed=3))
    first = [next(stream) for _ in range(3)]
    again = iter(ClipStream(episodes, clip_frames=8, clip_stride=2, captions=True, seed=3))
    assert all(torch.equal(a["video"], next(again)["video"]) for a in first)
    assert first[0]["video"].shape == (8, 3, 64, 64) and first[0]["caption"].startswith("the gripper ")
    broken = tmp_path / "broken"
    write_corpus(broken, episodes=2, probe_episodes=1)
    shard = bytearray((broken / "corpus-000000.tar").read_bytes())
    shard[5000] ^= 0xFF  # one flipped byte inside the first episode's frames
    (broken / "corpus-000000.tar").write_bytes(bytes(shard))
    with pytest.raises(ValueError, match="sha256 differs"):
        load_split(broken, "corpus")
    with pytest.raises(ValueError, match="fewer than the 33 frames"):
        ClipStream(episodes, clip_frames=17, clip_stride=2)


def test_captions_name_the_motion_and_what_the_gripper_ends_over():
    meta = {"eef": [[0.0, 0.0, 1.0], [0.1, -0.2, 0.9]], "colours": ["red", "blue"],
            "objects": [[[0.0, 0.0, 0.82], [0.0, 0.0, 0.82]], [[0.5, 0.5, 0.82], [0.12, -0.19, 0.82]]]}
    assert caption(meta, 0, 1) == ("the gripper moves left, towards the camera and down, ending over the blue cube. "
                                   "on the table: blue and red cubes.")
    meta["eef"][1] = [0.01, 0.0, 1.0]
    assert caption(meta, 0, 1).startswith("the gripper stays in place, ending over the table.")


def test_tube_masks_hide_the_same_positions_in_every_tubelet():
    visible, hidden = tube_mask(3, (4, 4), 0.6, 2, torch.Generator().manual_seed(0))
    assert len(hidden) == 3 * round(0.6 * 16) and len(visible) + len(hidden) == 48
    spatial = [set((hidden[(hidden >= 16 * t) & (hidden < 16 * (t + 1))] - 16 * t).tolist()) for t in range(3)]
    assert spatial[0] == spatial[1] == spatial[2]
    assert hierarchy_layers(24) == [5, 11, 17, 23] and hierarchy_layers(2) == [0, 0, 1, 1]


@pytest.mark.parametrize("kind,encoder,frames,extra", [
    ("jepa", "vjepa2_1_tiny_p16", 8, {}), ("jepa", "vjepa2_tiny", 4, {}), ("dino", "dinov2_tiny", 2, {}),
    ("dino", "dinov3_tiny", 2, {"gram_weight": 1.0, "gram_start": 0.0}), ("vae", "wan2_2_vae_tiny", 5, {}),
    ("video_text", "internvideo3_tiny", 4, {})])
def test_each_objective_trains_its_encoder_and_exports_what_the_registry_loads(kind, encoder, frames, extra, tmp_path):
    torch.manual_seed(0)
    objective = build_objective(kind, encoder, **extra)
    twin = build_encoder(encoder)
    episodes = [type("E", (), {"frames_FHWC": v, "meta": m})() for v, m in
                (frames_and_meta(s, 17, False) for s in range(4))]
    batch = next(iter(torch.utils.data.DataLoader(ClipStream(episodes, frames, 2, captions=True), batch_size=8)))
    optimizer = torch.optim.AdamW([p for p in objective.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    for step in range(3):
        loss = objective.loss(batch, step / 3)
        optimizer.zero_grad()
        loss["loss"].backward()
        optimizer.step()
        objective.after_step((step + 1) / 3)
        losses.append(float(loss["loss"]))
    assert all(np.isfinite(losses))
    exported = objective.export()
    assert not any(p.requires_grad for p in exported.parameters())
    changed = [k for k, v in exported.state_dict().items() if not torch.equal(v, twin.state_dict()[k])]
    assert changed, "training left the exported encoder at its random init"
    path = tmp_path / "weights.safetensors"
    save_weights(exported, path)
    fresh = build_encoder(encoder)
    load_weights(fresh, path)
    clip = batch["video"][:2, None, :2]
    torch.testing.assert_close(fresh.encode_context(clip, 1), exported.encode_context(clip, 1))


def test_the_jepa_variants_follow_their_architectures():
    v21, v2 = build_objective("jepa", "vjepa2_1_tiny_p16"), build_objective("jepa", "vjepa2_tiny")
    assert (v21.hierarchical, v21.dense_weight, v21.image_fraction) == (True, 0.5, 0.25)
    assert (v2.hierarchical, v2.dense_weight, v2.image_fraction) == (False, 0.0, 0.0)
    assert v21.predictor.head.out_features == 4 * 64 and v2.predictor.head.out_features == 64
    with pytest.raises(ValueError, match="trains V-JEPA encoders"):
        build_objective("jepa", "dinov2_tiny")
    with pytest.raises(ValueError, match="unknown pretraining objective"):
        build_objective("mae", "vjepa2_tiny")


def test_shipped_weights_register_as_pretrained_and_are_checked(tmp_path):
    encoder = build_encoder("vjepa2_tiny")
    with torch.no_grad():
        for p in encoder.parameters():
            p.add_(0.01)
    path = tmp_path / "vjepa2_tiny_testsim.safetensors"
    digest = save_weights(encoder, path)
    register_recipe({"name": "vjepa2_tiny_testsim", "base": "vjepa2_tiny", "objective": "jepa", "sha256": digest,
                     "date": "2026-12-18"}, path)
    row = next(r for r in describe_encoders() if r["name"] == "vjepa2_tiny_testsim")
    assert row["pretrained"] and row["family"] == "vjepa2"
    assert not next(r for r in describe_encoders() if r["name"] == "vjepa2_tiny")["pretrained"]
    loaded = build_encoder("vjepa2_tiny_testsim")
    torch.testing.assert_close(loaded.state_dict(), encoder.state_dict())
    damaged = bytearray(path.read_bytes())
    damaged[-3] ^= 0xFF
    path.write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match="sha256 differs"):
        build_encoder("vjepa2_tiny_testsim")


def test_the_vae_ships_its_latent_statistics(tmp_path):
    objective = build_objective("vae", "wan2_2_vae_tiny")
    objective.latents_mean.fill_(0.5)
    objective.latents_std.fill_(2.0)
    path = tmp_path / "vae.safetensors"
    save_weights(objective.export(), path)
    fresh = build_encoder("wan2_2_vae_tiny")
    load_weights(fresh, path)
    assert float(fresh.latents_mean.mean()) == 0.5 and float(fresh.latents_std.mean()) == 2.0


def test_the_linear_probe_reads_labels_the_frames_carry(corpus):
    episodes = load_split(corpus, "probe")
    encoder = build_encoder("vjepa2_1_tiny_p16")
    result = linear_probe(encoder, episodes)
    assert result["cell_accuracy_red"] > 0.8  # the red cube's column is painted into the frames
    assert result["cell_accuracy_green"] < 0.7  # the green cube's cell is not: about chance
    assert result["gripper_r2"] > 0.5 and result["test_samples"] == 6 * 4
    for episode in episodes:
        episode.meta["cells"]["red"] = int(np.random.default_rng(episode.meta["seed"] + 1).integers(4))
    assert linear_probe(encoder, episodes)["cell_accuracy_red"] < 0.7  # labels no longer in the pixels


@pytest.mark.integration
def test_the_stage_resumes_within_its_time_budget_and_the_driver_probes(corpus, tmp_path):
    from experiments import encoder_pretrain

    out = tmp_path / "out"
    (out / "corpus").parent.mkdir(parents=True)
    (out / "corpus").symlink_to(corpus)
    results = tmp_path / "probes.json"
    argv = ["--encoders", "vjepa2_1_tiny_p16", "--minutes", "0.1", "--out", str(out), "--results", str(results)]
    rows = encoder_pretrain.main(argv)
    row = rows[0]
    assert row["encoder"] == "vjepa2_1_tiny_p16_sim" and row["steps"] >= 1 and 6.0 <= row["train_seconds"] < 60
    assert set(row["probe"]["varied"]) >= {"cell_accuracy", "gripper_rmse_cm"} and set(row["random_twin_probe"]) == {
        "plain", "varied"} and row["shipped"] is False
    assert json.loads(results.read_text())["rows"][0]["weights_sha256"] == row["weights_sha256"]
    again = encoder_pretrain.main(argv)  # the budget is spent: nothing trains again
    assert again[0]["steps"] == row["steps"]


def test_the_shipping_rule_averages_the_probe_splits():
    from experiments.encoder_pretrain import beats

    def probe(plain_cells, varied_cells, plain_cm, varied_cm):
        return {"plain": {"cell_accuracy": plain_cells, "gripper_rmse_cm": plain_cm},
                "varied": {"cell_accuracy": varied_cells, "gripper_rmse_cm": varied_cm}}

    twin = probe(0.99, 0.31, 5.2, 13.1)
    assert beats(probe(0.99, 0.35, 4.7, 13.2), twin)  # better on average, though not on every split
    assert not beats(probe(0.99, 0.35, 5.6, 13.2), twin)  # a larger gripper error on average
    assert not beats(probe(0.90, 0.35, 4.7, 13.2), twin)  # a lower cell accuracy on average


SHIPPED = sorted(p.stem for p in __import__("vjepa_wam.encoders.pretrained", fromlist=["WEIGHTS_DIR"]).WEIGHTS_DIR.glob(
    "*.json"))


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_encoder_loads_checked_and_differs_from_its_twin(name):
    from vjepa_wam.encoders import encoder_entry
    from vjepa_wam.encoders.pretrained import WEIGHTS_DIR, read_recipe

    recipe = read_recipe(WEIGHTS_DIR / f"{name}.json")
    entry, base = encoder_entry(name), encoder_entry(recipe["base"])
    assert entry.pretrained and not base.pretrained and entry.family == base.family and entry.contract == base.contract
    assert recipe["probe"] and recipe["random_twin_probe"] and recipe["steps"] > 0
    trained, twin = build_encoder(name), build_encoder(recipe["base"])
    clip = torch.randint(0, 256, (1, 1, 2, 3, 64, 64), dtype=torch.uint8)
    assert not torch.allclose(trained.encode_context(clip, 1), twin.encode_context(clip, 1))


def test_the_dino_image_token_depends_on_the_image_at_the_registry_init():
    objective = build_objective("dino", "dinov2_tiny")
    frames = torch.rand(8, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        tokens = objective.tokens(objective.teacher, objective._normalize(frames))
    # the CLS token alone is nearly the same for every image (a uniform teacher after centring); CLS + mean patch is not
    assert float(tokens[:, 0].std(0).mean()) < 1e-3 < float(objective.image_token(tokens).std(0).mean())


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_encoder_is_identified_by_its_file_s_sha256(name):
    from vjepa_wam.encoders.pretrained import WEIGHTS_DIR, read_recipe
    from vjepa_wam.encoders.registry import weights_identity

    recipe = read_recipe(WEIGHTS_DIR / f"{name}.json")
    assert weights_identity(name, None) == recipe["sha256"] == build_encoder(name).identity()["weights_sha256"]
    assert weights_identity(recipe["base"], None) is None  # the random twin: the seeded init
