"""DrQ random shift: what it moves, and that the policy applies it in training only."""

import pytest
import torch
import torch.nn.functional as F

from conftest import tiny_batch, tiny_config
from lerobot_ctvam.nn.augment import random_shift
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def test_random_shift_is_one_crop_of_the_padded_images_per_sample():
    pad = 3
    images = torch.rand(5, 2, 3, 16, 16)  # (B, T, C, H, W)
    shifted = random_shift(images, pad, generator=torch.Generator().manual_seed(0))
    padded = F.pad(images.flatten(1, 2), (pad,) * 4, mode="replicate").view(5, 2, 3, 22, 22)
    offsets = []
    for b in range(5):
        matches = [
            (dy, dx)
            for dy in range(2 * pad + 1)
            for dx in range(2 * pad + 1)
            if torch.equal(shifted[b], padded[b, :, :, dy : dy + 16, dx : dx + 16])
        ]
        assert len(matches) == 1  # every frame and channel of a sample moved by the same offset
        offsets.append(matches[0])
    assert len(set(offsets)) > 1  # samples get their own offsets
    assert random_shift(images, 0) is images


def test_policy_shifts_images_in_training_only():
    torch.manual_seed(0)
    shifted = CTVAMPolicy(tiny_config(image_random_shift=4))
    plain = CTVAMPolicy(tiny_config(image_random_shift=0))
    plain.load_state_dict(shifted.state_dict())
    batch = tiny_batch(shifted.config)

    def loss(policy, training):
        policy.train(training)
        torch.manual_seed(1)
        return policy(batch)[0]

    torch.testing.assert_close(loss(shifted, training=False), loss(plain, training=False))
    assert not torch.allclose(loss(shifted, training=True), loss(plain, training=True))


def test_shift_of_half_the_image_is_refused():
    with pytest.raises(ValueError, match="image_random_shift"):
        tiny_config(image_random_shift=16)
