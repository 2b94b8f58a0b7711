"""lerobot-train resuming (or fine-tuning from) a checkpoint with an aux target: LeRobot sets the saved
normaliser's features to the policy's inputs and outputs, and the aux target, no input, must still be
normalised for its loss as in the first run."""

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from conftest import ACTION_DIM, STATE_DIM, tiny_config
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def test_resume_overrides_keep_the_aux_target_normalised(tmp_path):
    config = tiny_config(aux_target_key=OBS_ENV_STATE)
    config.input_features[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (6,))  # as make_policy sets it
    policy = CTVAMPolicy(config)
    stats = {
        OBS_ENV_STATE: {"mean": torch.linspace(-1, 1, 6), "std": torch.linspace(0.5, 2, 6)},
        OBS_STATE: {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
        ACTION: {"min": -torch.ones(ACTION_DIM), "max": torch.ones(ACTION_DIM)},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path)
    # lerobot_train.py's preprocessor_overrides for --resume=true and for --policy.path fine-tuning
    resume = {"normalizer_processor": {"features": {**config.input_features, **config.output_features},
                                       "norm_map": config.normalization_mapping}}  # fmt: skip
    target = torch.ones(1, 6)
    expected = (target - stats[OBS_ENV_STATE]["mean"]) / (stats[OBS_ENV_STATE]["std"] + 1e-8)
    for overrides in ({}, resume):
        loaded, _ = make_pre_post_processors(config, pretrained_path=str(tmp_path), preprocessor_overrides=overrides)
        normalizer = loaded.steps[-1]
        normalised = normalizer({"observation": {OBS_ENV_STATE: target}})["observation"][OBS_ENV_STATE]
        torch.testing.assert_close(normalised, expected)
