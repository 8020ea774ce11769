"""Sample construction: clip indices, action chunks and masks, instruction choice, shared augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vjepa_wam.core import constants as K
from vjepa_wam.data.samples import (
    CLIP_OFFSETS_DROID,
    SampleSpec,
    action_chunk,
    augment_clip,
    choose_instruction,
    clip_indices,
    clip_video,
    low_dim_sample,
)
from vjepa_wam.data.shards import Episode


def _episode(t_count=10):
    frames = np.arange(t_count, dtype=np.uint8)[:, None, None, None] * np.ones((1, 4, 4, 3), np.uint8)
    return Episode(
        "ep",
        {"a": frames, "b": frames + 100},
        np.arange(t_count * 2, dtype=np.float32).reshape(t_count, 2),
        np.arange(t_count * 3, dtype=np.float32).reshape(t_count, 3),
        ["x", "y", "z"],
        20.0,
    )


def test_clip_indices_clamp_to_episode():
    np.testing.assert_array_equal(clip_indices(0, 10, (-4, 0, 4, 8)), [0, 0, 4, 8])
    np.testing.assert_array_equal(clip_indices(7, 10, (-4, 0, 4, 8)), [3, 7, 9, 9])


def test_action_chunk_masks_and_repeats_past_the_end():
    actions = np.arange(10, dtype=np.float32).reshape(5, 2)
    chunk, mask = action_chunk(actions, 3, 4)
    np.testing.assert_array_equal(chunk, [[6, 7], [8, 9], [8, 9], [8, 9]])
    np.testing.assert_array_equal(mask, [[True, True], [True, True], [False, False], [False, False]])
    chunk, mask = action_chunk(actions, 0, 3, stride=2)
    np.testing.assert_array_equal(chunk[:, 0], [0, 4, 8])
    assert mask.all()


def test_clip_and_low_dim_sample():
    ep, spec = _episode(), SampleSpec((-2, 0, 2, 4), context_frames=2, chunk=3)
    video = clip_video(ep, 1, spec, ["b", "a"])
    assert video.shape == (2, 4, 3, 4, 4) and video.dtype == np.uint8
    np.testing.assert_array_equal(video[1, :, 0, 0, 0], [0, 1, 3, 5])  # view order as requested
    assert video[0, 0, 0, 0, 0] == 100
    s = low_dim_sample(ep, 1, spec, seed=0)
    assert s[K.SAMPLE_ID] == "ep/1" and s[K.INSTRUCTION] in ep.instructions
    np.testing.assert_array_equal(s[K.STATE], ep.state[1])
    assert s[K.ACTIONS].shape == (3, 2) and s[K.ACTION_MASK].all()


def test_instruction_choice_is_seeded_and_covers_all():
    picks = {choose_instruction(["a", "b", "c"], 7, f"ep/{t}") for t in range(60)}
    assert picks == {"a", "b", "c"}
    assert [choose_instruction(["a", "b", "c"], 7, f"ep/{t}") for t in range(20)] == [
        choose_instruction(["a", "b", "c"], 7, f"ep/{t}") for t in range(20)
    ]


def test_spec_validation_and_droid_geometry():
    spec = SampleSpec(CLIP_OFFSETS_DROID, 2, chunk=0, decision_stride=3)
    assert (spec.context_tubelets, spec.future_tubelets) == (1, 4) and list(spec.decision_steps(10)) == [0, 3, 6, 9]
    with pytest.raises(ValueError, match="even number"):
        SampleSpec((-4, 0, 4), chunk=0)
    with pytest.raises(ValueError, match="contain 0"):
        SampleSpec((1, 2, 3, 4), chunk=0)


def test_augmentation_is_shared_across_frames_and_views():
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 255, (3, 32, 32), dtype=torch.uint8, generator=g)
    video = image.expand(2, 5, 3, 32, 32).clone()  # the same picture in every frame and view
    out = augment_clip(video, np.random.default_rng(1))
    assert out.shape == video.shape and out.dtype == torch.uint8
    assert (out == out[0, 0]).all()  # one crop + rotation for the whole clip
    assert (out != video).any()
    identity = augment_clip(video, np.random.default_rng(1), min_area=1.0, max_degrees=0.0)
    assert (identity.int() - video.int()).abs().max() <= 1
