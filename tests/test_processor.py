"""CT-VAM's preprocessor on the inputs users really pass: raw camera frames, histories, odd dtypes, task lists."""

import pytest
import torch
from lerobot.utils.constants import OBS_STATE

from conftest import IMAGE, PRIMARY, STATE_DIM, TASKS, WRIST, tiny_config
from lerobot_ctvam.processor_ctvam import CameraFramesProcessorStep, make_ctvam_pre_post_processors

RAW = 40  # frames arrive at another resolution than the backbone's


def raw_batch(batch_size=2, seed=0, **overrides):
    g = torch.Generator().manual_seed(seed)
    batch = {key: torch.rand(batch_size, 3, RAW, RAW, generator=g) for key in (PRIMARY, WRIST)}
    batch[OBS_STATE] = torch.randn(batch_size, STATE_DIM, generator=g)
    batch["task"] = [TASKS[i % len(TASKS)] for i in range(batch_size)]
    return {**batch, **overrides}


@pytest.fixture(scope="module")
def pre():
    return make_ctvam_pre_post_processors(tiny_config(), dataset_stats=None)[0]


def test_uint8_frames_are_scaled_not_clamped_to_white(pre):
    floats = raw_batch()
    uint8 = {**floats, **{k: (floats[k] * 255).round().to(torch.uint8) for k in (PRIMARY, WRIST)}}
    a, b = pre(dict(floats)), pre(dict(uint8))
    torch.testing.assert_close(a[PRIMARY], b[PRIMARY], atol=0.02, rtol=0)  # 1/255 quantisation, normalised
    assert b[PRIMARY].std() > 0.5  # not a constant (all-white) image


@pytest.mark.parametrize(
    "frames, message",
    [
        (lambda f: f * 255, r"values in \[.*\]; CT-VAM takes float frames in \[0, 1\]"),
        (lambda f: f.permute(0, 2, 3, 1), r"channels last"),
        (lambda f: f[:, :1], r"RGB frames as \(\.\.\., 3, H, W\)"),
        (lambda f: (f * 100).long(), r"dtype torch.int64"),
    ],
)
def test_bad_frames_are_refused_with_key_and_reason(pre, frames, message):
    batch = raw_batch()
    batch[WRIST] = frames(batch[WRIST])
    with pytest.raises(ValueError, match=rf"Camera '{WRIST}'.*" + message):
        pre(batch)


def test_histories_are_resized_and_pad_flags_left_alone():
    step = CameraFramesProcessorStep(camera_keys=[PRIMARY], size=IMAGE)
    frames = torch.rand(2, 2, 3, RAW, RAW)  # (B, T, 3, H, W): n_obs_steps = 2
    pad = torch.tensor([[True, False], [False, False]])
    out = step.observation({PRIMARY: frames, f"{PRIMARY}_is_pad": pad})
    assert out[PRIMARY].shape == (2, 2, 3, IMAGE, IMAGE)
    one = step.observation({PRIMARY: frames[:, 1]})[PRIMARY]
    torch.testing.assert_close(out[PRIMARY][:, 1], one)  # each frame resized as on its own
    assert out[f"{PRIMARY}_is_pad"] is pad


def test_float64_state_is_cast(pre):
    batch = raw_batch(**{OBS_STATE: torch.randn(2, STATE_DIM, dtype=torch.float64)})
    assert pre(batch)[OBS_STATE].dtype == torch.float32


@pytest.mark.parametrize("tasks", [[TASKS[0]], [TASKS[0]] * 3, []])
def test_task_list_must_match_the_batch(pre, tasks):
    with pytest.raises(ValueError, match=r"2 observations but \d task string"):
        pre(raw_batch(task=tasks))


def test_images_are_imagenet_normalised_without_dataset_stats(pre):
    black = raw_batch(**{PRIMARY: torch.zeros(2, 3, RAW, RAW)})
    out = pre(black)[PRIMARY]
    expected = -torch.tensor([0.485, 0.456, 0.406]) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(out[0, :, 0, 0], expected)
