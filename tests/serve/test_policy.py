"""WAMPolicy from plain parts: a checkpoint read without the LightningModule runs the inference core, which equals
the model's own ``predict_actions`` on the same requests and noise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vjepa_wam.models.inference import InferenceOptions
from vjepa_wam.modules import WorldActionTraining
from vjepa_wam.policy import WAMPolicy
from vjepa_wam.policy.request import PolicyRequest


def requests(n: int, size: int = 64, seed: int = 0) -> list[PolicyRequest]:
    rng = np.random.default_rng(seed)
    prompts = ["put the bowl on the plate", "open the drawer", "put the bowl on the plate"]
    return [PolicyRequest({v: rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8) for v in ("agentview", "wrist")},
                          rng.normal(size=8).astype(np.float32), prompts[i % 3], f"libero/t/{i}") for i in range(n)]


def reference_actions(module, policy: WAMPolicy, batch: list[PolicyRequest]) -> np.ndarray:
    """The rollout computation by the model's own code: encoder context call + predict_actions, padded prompts."""
    video = policy._video(batch)
    context = module.frozen_encoder.encode_context(video, 1).float()
    tokens, mask = policy.text_encoder.encode([r.instruction for r in batch])
    state = policy.normalizer.normalize_state(torch.from_numpy(np.stack([r.state for r in batch]))).float()
    noise = torch.stack([policy.noise.draw([r.episode_id])[0] for r in batch])
    actions = module.model.predict_actions(context, tokens.float(), mask, state, steps=module.wam.euler_steps,
                                           noise_BKA=noise)
    return policy.normalizer.denormalize_actions(actions).numpy()


def test_checkpoint_policy_equals_predict_actions(tiny_layout_checkpoint):
    module = WorldActionTraining.load_from_checkpoint(tiny_layout_checkpoint, map_location="cpu").eval()
    batch = requests(3)
    got = np.stack(WAMPolicy.from_checkpoint(tiny_layout_checkpoint).act(batch))
    expected = reference_actions(module, WAMPolicy.from_checkpoint(tiny_layout_checkpoint), batch)
    assert got.shape == (3, 16, 7) and np.isfinite(got).all()
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=1e-5)
    assert np.abs(got[0] - got[2]).max() > 1e-3  # same prompt, other frames and noise: another chunk
    from_module = WAMPolicy.from_module(module).act(batch)
    np.testing.assert_allclose(np.stack(from_module), got, atol=1e-6, rtol=1e-6)


def test_any_image_size_is_resized_and_bf16_stays_close(tiny_layout_checkpoint):
    policy = WAMPolicy.from_checkpoint(tiny_layout_checkpoint)
    small, large = requests(2, size=64, seed=3), requests(2, size=224, seed=3)
    assert policy.image_size == 64
    out_large = np.stack(policy.act(large))
    assert out_large.shape == (2, 16, 7) and np.isfinite(out_large).all()
    fast = WAMPolicy.from_checkpoint(tiny_layout_checkpoint, options=InferenceOptions(dtype="bfloat16"))
    full, half = np.stack(WAMPolicy.from_checkpoint(tiny_layout_checkpoint).act(small)), np.stack(fast.act(small))
    span = policy.normalizer.actions_high.numpy() - policy.normalizer.actions_low.numpy()
    assert np.abs(full - half).max() <= 0.05 * span.max()


def test_blind_policy_skips_the_encoder(tiny_layout_checkpoint):
    policy = WAMPolicy.from_checkpoint(tiny_layout_checkpoint)
    policy_blind = WAMPolicy(policy.core.model, policy.encoder, policy.text_encoder, policy.normalizer, policy.views,
                             euler_steps=4, blind=True)
    assert policy_blind.core.encoder is None
    a, b = requests(1, seed=1), requests(1, seed=2)
    b[0].state, b[0].episode_id = a[0].state, a[0].episode_id  # other frames only
    policy_blind.noise = None  # torch's global generator, seeded below
    torch.manual_seed(0)
    first = policy_blind.act(a)[0]
    torch.manual_seed(0)
    second = policy_blind.act(b)[0]
    np.testing.assert_array_equal(first, second)  # the frames do not matter


def test_a_stage_mismatch_is_one_clear_error(tmp_path, tiny_layout_checkpoint):
    ckpt = torch.load(tiny_layout_checkpoint, map_location="cpu", weights_only=False)
    ckpt["vjepa_wam"]["stage"] = "predictor_pretraining"
    torch.save(ckpt, tmp_path / "pre.ckpt")
    with pytest.raises(ValueError, match="needs a world_action checkpoint"):
        WAMPolicy.from_checkpoint(tmp_path / "pre.ckpt")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        WAMPolicy.from_checkpoint(tmp_path / "missing.ckpt")


def test_rtc_requests_hold_the_running_plan_in_process_and_through_the_server(tiny_layout_checkpoint):
    from vjepa_wam.control import ActionPrefix
    from vjepa_wam.serve.protocol import ObservationSpec, packb, unpackb
    from vjepa_wam.serve.server import Batcher

    def act(prefix=None, index=0):
        (request,) = requests(1)
        request.episode_id, request.prefix = f"libero/t/{index}", prefix
        return WAMPolicy.from_checkpoint(tiny_layout_checkpoint).act([request])[0]

    plain, running = act(), act(index=1)  # another episode's noise: another plan
    assert np.abs(plain - running).max() > 1e-3
    unguided = act(ActionPrefix(running[4:], frozen_steps=0, max_guidance=0.0))
    np.testing.assert_allclose(unguided, plain, atol=1e-6)  # the core's precomputed flow-time modulations: rounding
    prefix = ActionPrefix(running[4:], frozen_steps=3, max_guidance=5.0)
    held = act(prefix)
    np.testing.assert_allclose(held[:3], running[4:7], atol=1e-5)  # the frozen rows, through (de)normalization
    assert np.abs(held[3:] - plain[3:]).max() > 1e-3

    spec = ObservationSpec(["agentview", "wrist"], state_dim=8, chunk=16, action_dim=7)
    (request,) = requests(1)
    wire = {"observation/image": request.frames["agentview"][1], "observation/wrist_image": request.frames["wrist"][1],
            "observation/state": request.state, "prompt": request.instruction, "rtc_prefix": prefix.to_dict()}
    parsed = spec.parse(unpackb(packb(wire)))  # over openpi's framing
    np.testing.assert_array_equal(parsed.prefix.actions_PA, prefix.actions_PA)
    assert (parsed.prefix.frozen_steps, parsed.prefix.max_guidance) == (3, 5.0)
    policy = WAMPolicy.from_checkpoint(tiny_layout_checkpoint)
    noise = policy.noise.draw(["libero/t/0"])[0].numpy()
    served = Batcher(policy, 4, 0.0).infer([request.replace(noise=noise, prefix=parsed.prefix)])[0]
    np.testing.assert_allclose(served, held, atol=1e-5)  # the server samples the same real-time chunk
    with pytest.raises(ValueError, match=r"'rtc_prefix' must be \{'actions': \(P <= 16, 7\) floats"):
        spec.parse({**wire, "rtc_prefix": {"actions": np.zeros((20, 7)), "frozen_steps": 2, "max_guidance": 1.0}})
    with pytest.raises(ValueError, match="'rtc_prefix' must be"):
        spec.parse({**wire, "rtc_prefix": {"actions": np.zeros((4, 7)), "frozen_steps": 9, "max_guidance": 1.0}})
