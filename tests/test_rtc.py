"""LeRobot's RTC contract: predict_action_chunk(prev_chunk_left_over, inference_delay, ...) with every inpainting,
called as LeRobot's chunk prediction (`lerobot.inference.predict_chunk`, shared by lerobot-rollout's RTC engine
and lerobot-policy-server) calls it."""

import pytest
import torch
from lerobot.inference import ExecutionMode, predict_chunk, supports_rtc_inference, validate_local_chunk_policy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from conftest import STATE_DIM, tiny_batch, tiny_config
from lerobot_ctvam.sampling.flow import uniform_noise
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

H, D = 8, 4  # the tiny config's chunk and action dims
HORIZON = RTCConfig().execution_horizon  # LeRobot's default, 10: longer than the chunk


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


def leftover(real: int, seed: int = 1) -> torch.Tensor:
    """(real, d_a) normalised actions of the executing chunk."""
    return torch.rand(real, D, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def engine_leftover(real: int) -> torch.Tensor:
    """What LeRobot's engines pass: the leftover, its last action repeated up to the execution horizon."""
    prev = leftover(real)
    return torch.cat([prev, prev[-1:].expand(HORIZON - real, -1)])


def lerobot_chunk(policy, observation, prev: torch.Tensor, delay: int) -> torch.Tensor:
    """The (H, d_a) model-space chunk LeRobot's chunk prediction gets from the policy in RTC mode."""
    stats = {
        OBS_STATE: {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
        ACTION: {"min": -torch.ones(D), "max": torch.ones(D)},
    }
    _, postprocessor = make_pre_post_processors(policy.config, dataset_stats=stats)
    policy.reset()
    prediction = predict_chunk(
        policy, postprocessor, observation, spec=policy.chunk_inference_spec(), mode=ExecutionMode.RTC_GUIDED,
        canonical_action_dim=D, model_action_dim=None, device="cpu", rtc_horizon=HORIZON, inference_delay=delay,
        model_continuation=prev, canonical_continuation=prev,
    )  # fmt: skip
    return prediction.model_actions


def test_lerobot_rtc_engine_accepts_the_policy(policy):
    assert supports_rtc_inference(policy)  # the checks lerobot-rollout --inference.type=rtc makes
    assert ExecutionMode.RTC_GUIDED in validate_local_chunk_policy(policy).modes
    with pytest.raises(ValueError, match="n_obs_steps=1"):  # CT-VAM's own history would not follow the robot
        validate_local_chunk_policy(CTVAMPolicy(tiny_config(n_obs_steps=2)))


@pytest.mark.parametrize("inpainting", ["fci", "hard"])
def test_the_chunk_starts_with_the_actions_sure_to_run_during_inference(inpainting, observation):
    """LeRobot's engines pass d = ceil(L * fps), so d - 1 or d actions run while the chunk is computed. Only
    the d - 1 sure to run are fixed: one fixed that does not run is executed from the new chunk, and the next
    chunk, requested at once, fixes the old plan again (docs/deploy.md, "Why FCI stalled at a delay of 2")."""
    policy = CTVAMPolicy(tiny_config(inpainting=inpainting))
    prev = leftover(real=6)
    out = lerobot_chunk(policy, observation, prev, delay=3)
    assert torch.equal(out[:2], prev[:2])  # exact: these actions run while the chunk is computed
    assert not torch.allclose(out[2], prev[2], atol=1e-3)  # the rest is the new plan
    out = lerobot_chunk(policy, observation, prev, delay=2)
    assert torch.equal(out[:1], prev[:1]) and not torch.allclose(out[1], prev[1], atol=1e-3)
    # A short leftover, padded by LeRobot up to its horizon of 10, past the chunk of 8.
    prev = leftover(real=3)
    assert torch.equal(lerobot_chunk(policy, observation, prev, delay=3)[:2], prev[:2])
    # Delays 1 and 0 (the policy server's warm-up call with a leftover) still join at one action.
    for delay in (1, 0):
        assert torch.equal(lerobot_chunk(policy, observation, prev, delay=delay)[:1], prev[:1])


def test_rtc_guidance_takes_the_engine_s_horizon_past_the_chunk(observation):
    prev = leftover(real=6)
    out = lerobot_chunk(CTVAMPolicy(tiny_config(inpainting="rtc")), observation, prev, delay=2)
    assert out.shape == (H, D) and not torch.equal(out[:2], prev[:2])  # guided, not clamped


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
