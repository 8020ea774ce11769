"""Registry: names, lookup errors, ``describe_encoders`` counts against paper Table 4, build options."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.encoders.common import TINY
from vjepa_wam.encoders import (
    PreprocessContract,
    build_encoder,
    describe_encoders,
    encoder_entry,
    list_encoders,
    register_encoder,
)

REAL = (
    "vjepa2_1_vitl16",
    "vjepa2_1_vitg16",
    "vjepa2_vitl16",
    "vjepa2_vitg16",
    "dinov2_vitl14",
    "dinov3_vitl16",
    "wan2_2_vae",
    "internvideo2_1b",
    "internvideo3_vit",
)
# Paper Table 4 (frozen visual encoder only); WAN and InternVideo3: the count of what is run.
TABLE_Q2 = {
    "vjepa2_1_vitl16": 304e6,
    "vjepa2_1_vitg16": 1.01e9,
    "vjepa2_vitl16": 304e6,
    "vjepa2_vitg16": 1.01e9,
    "dinov2_vitl14": 304e6,
    "dinov3_vitl16": 303e6,
    "wan2_2_vae": 150e6,
    "internvideo3_vit": 416e6,
}
DIMS = {
    "vjepa2_1_vitl16": 1024,
    "dinov2_vitl14": 1024,
    "dinov3_vitl16": 1024,
    "wan2_2_vae": 48,
    "internvideo3_vit": 1152,
}


@pytest.fixture(scope="module")
def rows() -> dict[str, dict]:
    return {r["name"]: r for r in describe_encoders()}


def test_every_fixed_name_is_registered_and_every_family_has_a_tiny_variant():
    names = set(list_encoders())
    assert set(REAL) | set(TINY) <= names
    families = {encoder_entry(n).family for n in REAL}
    tiny_families = {encoder_entry(n).family for n in TINY}
    assert families == tiny_families


def test_describe_reports_table_q2_parameter_counts_within_ten_percent(rows):
    for name, paper in TABLE_Q2.items():
        assert abs(rows[name]["params"] - paper) / paper < 0.10, (name, rows[name]["params"])


def test_describe_rows_carry_the_contract_and_latents_align_across_real_families(rows):
    for name in REAL:
        row = rows[name]
        assert set(row) >= {"name", "family", "params", "dim", "grid", "frames_per_tubelet", "weight_format"}
        assert row["grid"] == [14, 14], name  # paper appendix "Input alignment"
        assert isinstance(row["params"], int) and row["params"] > 0
    for name, dim in DIMS.items():
        assert rows[name]["dim"] == dim
    assert rows["dinov2_vitl14"]["resolution"] == 196 and rows["dinov3_vitl16"]["resolution"] == 224
    assert rows["dinov2_vitl14"]["frames_per_tubelet"] == [1] and rows["vjepa2_1_vitl16"]["frames_per_tubelet"] == [
        0,
        1,
    ]


def test_duplicate_registration_raises():
    with pytest.raises(ValueError, match="already registered"):
        register_encoder(encoder_entry("vjepa2_1_tiny"))


def test_tiny_variants_are_tagged_and_one_per_family_is_swept():
    from vjepa_wam.encoders import tiny_encoders

    names = tiny_encoders()
    assert "vjepa2_1_tiny" in names and "dinov2_tiny" in names and len(names) >= 7
    entries = [encoder_entry(n) for n in names]
    assert all(e.tiny and not e.pretrained for e in entries)
    assert len({e.family for e in entries}) == len(names)  # one per family
    assert encoder_entry("vjepa2_1_tiny_p16").tiny and not encoder_entry("vjepa2_1_vitl16").tiny
    assert "vjepa2_1_tiny_p16" not in names  # the family's first tiny variant by name is the one swept


def test_unknown_name_lists_the_closest_names():
    with pytest.raises(ValueError, match="vjepa2_1_vitl16") as err:
        encoder_entry("vjepa21_vitl16")
    assert "unknown encoder" in str(err.value)


def test_meta_build_needs_no_memory_and_refuses_weights():
    enc = build_encoder("vjepa2_1_vitg16", device="meta")
    assert all(p.is_meta for p in enc.parameters())
    with pytest.raises(ValueError, match="meta"):
        build_encoder("vjepa2_1_tiny", weights="x.pt", device="meta")


def test_resolution_override_moves_the_grid_and_bad_options_raise():
    enc = build_encoder("vjepa2_1_vitl16", device="meta", resolution=256)  # DROID pretraining: 16x16
    assert enc.contract.grid == (16, 16) and enc.contract.resolution == 256
    with pytest.raises(ValueError, match="unknown option"):
        build_encoder("dinov2_tiny", depth=3)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        build_encoder("dinov2_tiny", resolution=60)


def test_contract_validation_and_key():
    c = encoder_entry("vjepa2_1_tiny").contract
    assert c.key() == dataclasses.replace(c).key() and c.key() != dataclasses.replace(c, resolution=72).key()
    with pytest.raises(ValueError, match="frames_per_tubelet"):
        PreprocessContract(64, (0.5,) * 3, (0.5,) * 3, 8, 2, (2,), 16)


def test_missing_path_and_unreachable_hub_id_raise_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        build_encoder("vjepa2_1_tiny", weights=str(tmp_path / "absent.pt"))
    with pytest.raises(FileNotFoundError, match="hub id"):  # offline (HF_HUB_OFFLINE=1): nothing downloads
        build_encoder("vjepa2_tiny", weights="facebook/not-a-released-vjepa2-model")


def test_build_is_frozen_on_the_requested_device():
    enc = build_encoder("dinov2_tiny", device=torch.device("cpu"))
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())
    assert enc.identity()["name"] == "dinov2_tiny" and enc.identity()["key"] == enc.contract.key()
