"""LeRobot's RTC contract: predict_action_chunk(prev_chunk_left_over, inference_delay, ...) with every inpainting."""

import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference

from conftest import tiny_batch, tiny_config
from lerobot_ctvam.flow import uniform_noise
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

H, D = 8, 4  # the tiny config's chunk and action dims


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return CTVAMPolicy(tiny_config())


@pytest.fixture(scope="module")
def observation():
    batch = tiny_batch(tiny_config(), batch_size=1)
    return {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}


def chunk(policy, observation, noise, **kwargs):
    policy.reset()
    return policy.predict_action_chunk(observation, noise=noise.clone(), **kwargs)


def engine_leftover(real: int, horizon: int = 10, seed: int = 1) -> torch.Tensor:
    """What LeRobot's RTC engine passes: (T, d_a), the real leftover then zero rows up to the horizon."""
    prev = torch.zeros(horizon, D)
    prev[:real] = torch.rand(real, D, generator=torch.Generator().manual_seed(seed)) * 2 - 1
    return prev


def test_lerobot_rtc_engine_accepts_the_policy(policy):
    assert supports_rtc_inference(policy)  # the check lerobot-rollout --inference.type=rtc makes


@pytest.mark.parametrize("inpainting", ["fci", "hard"])
def test_the_chunk_starts_with_the_actions_executed_during_inference(inpainting, policy, observation):
    noise = uniform_noise((1, H, D), generator=torch.Generator().manual_seed(0))
    prev = engine_leftover(real=6)
    out = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=2, inpainting=inpainting)
    assert torch.equal(out[0, :2], prev[:2])  # exact: these actions run while the chunk is computed
    assert not torch.allclose(out[0, 2], prev[2], atol=1e-3)  # the rest is the new plan
    # Delay 0 (the engine's first calls, before it has measured a latency) still joins at one action.
    out = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=0, inpainting=inpainting)
    assert torch.equal(out[0, :1], prev[:1])


def test_the_engine_s_zero_padding_is_not_inpainted(policy, observation):
    noise = uniform_noise((1, H, D), generator=torch.Generator().manual_seed(0))
    prev = engine_leftover(real=3)
    out = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=5)
    assert torch.equal(out[0, :3], prev[:3])
    assert (out[0, 3:5].abs().amax(dim=-1) > 1e-3).all()  # not the zero rows the engine padded with


def test_rtc_guidance_pulls_the_chunk_toward_the_leftover(policy, observation):
    noise = uniform_noise((1, H, D), generator=torch.Generator().manual_seed(0))
    prev = engine_leftover(real=6)
    free = chunk(policy, observation, noise)
    guided = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=2, inpainting="rtc")
    free_error = (free[0, :2] - prev[:2]).abs().mean()
    guided_error = (guided[0, :2] - prev[:2]).abs().mean()
    assert guided_error < 0.3 * free_error  # a time or sign slip in the convention pushes it away instead
    assert not torch.equal(guided[0, :2], prev[:2])  # guidance approaches, it does not clamp


def test_rtc_guidance_follows_the_configured_schedule(observation):
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config(inpainting="rtc"))
    noise = uniform_noise((1, H, D), generator=torch.Generator().manual_seed(0))
    prev = engine_leftover(real=6)
    default = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=2)
    policy.config.rtc_config = RTCConfig(max_guidance_weight=0.5)  # what lerobot-rollout sets, then
    policy.init_rtc_processor()
    weak = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=2)
    assert (weak[0, :2] - prev[:2]).abs().mean() > (default[0, :2] - prev[:2]).abs().mean()


def test_without_inpainting_the_leftover_is_ignored(policy, observation):
    noise = uniform_noise((1, H, D), generator=torch.Generator().manual_seed(0))
    free = chunk(policy, observation, noise)
    out = chunk(policy, observation, noise, prev_chunk_left_over=engine_leftover(6), inference_delay=2, inpainting="none")
    assert torch.equal(out, free)


def test_the_config_chooses_the_default_inpainting(tmp_path, observation):
    torch.manual_seed(0)
    saved = CTVAMPolicy(tiny_config(inpainting="hard"))
    saved.save_pretrained(tmp_path)
    policy = CTVAMPolicy.from_pretrained(tmp_path)
    assert policy.config.inpainting == "hard"
    noise = uniform_noise((1, H, D), generator=torch.Generator().manual_seed(0))
    prev = engine_leftover(real=6)
    by_default = chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=3)
    assert torch.equal(by_default, chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=3, inpainting="hard"))
    assert not torch.equal(by_default, chunk(policy, observation, noise, prev_chunk_left_over=prev, inference_delay=3, inpainting="fci"))
    with pytest.raises(ValueError, match="inpainting"):
        tiny_config(inpainting="soft")


def test_bad_leftovers_are_refused(policy, observation):
    with pytest.raises(ValueError, match="action dims"):
        policy.predict_action_chunk(observation, prev_chunk_left_over=torch.ones(4, D + 1), inference_delay=1)
    with pytest.raises(ValueError, match="prev_chunk_left_over"):
        policy.predict_action_chunk(observation, prev_chunk_left_over=torch.ones(2, 2, 4, D), inference_delay=1)
    with pytest.raises(ValueError, match="inpainting"):
        policy.predict_action_chunk(observation, prev_chunk_left_over=torch.ones(4, D), inpainting="soft")
