"""ctvam-bench perception: the perception head's error per task and target dimension, in the dataset's units."""

import draccus
import numpy as np
import pytest
import torch
from conftest import TINY, write_fetch_checkpoint
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.envs.fetch_spec import ACTION_NAMES, STATE_NAMES, TASK_DESCRIPTIONS
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.bench.perception import perception_errors, table
from lerobot_ctvam.envs.record import RecordConfig, record

SIZE = 32
TASKS = ("reach", "push")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("perception") / "data"
    record(draccus.parse(RecordConfig, args=[
        "--env.type=fetch", f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}", f"--root={root}",
        f"--tasks={','.join(TASKS)}", "--episodes_per_task=2", "--positions=true", "--seed=3",
    ]))
    return root


def constant_head_checkpoint(path, mean: np.ndarray, std: np.ndarray, bias: np.ndarray):
    """A tiny Fetch CT-VAM whose perception head predicts the normalised value `bias` for every frame."""
    features = {f"observation.images.{v}": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for v in ("external", "gripper")}
    features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),))
    features[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (6,))
    config = CTVAMConfig(
        input_features=features, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (len(ACTION_NAMES),))},
        **{**TINY, "image_size": SIZE, "tasks": [TASK_DESCRIPTIONS[t] for t in TASKS], "aux_target_key": OBS_ENV_STATE},
    )
    policy = CTVAMPolicy(config)
    last = policy.model.perception.mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(bias))
    stats = {
        OBS_STATE: {"mean": torch.zeros(len(STATE_NAMES)), "std": torch.ones(len(STATE_NAMES))},
        ACTION: {"min": -torch.ones(len(ACTION_NAMES)), "max": torch.ones(len(ACTION_NAMES))},
        OBS_ENV_STATE: {"mean": torch.as_tensor(mean), "std": torch.as_tensor(std)},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


@pytest.mark.slow
def test_errors_are_in_dataset_units_per_task_on_all_and_first_frames(recording, tmp_path):
    mean, std = np.array([1.3, 0.7, 0.4, 1.3, 0.7, 0.5]), np.array([0.1, 0.2, 0.05, 0.1, 0.1, 0.1])
    bias = np.array([0.5, -1.0, 0.2, 0.0, 1.5, -0.3])
    ckpt = constant_head_checkpoint(tmp_path / "ckpt", mean, std, bias)
    results = perception_errors(str(ckpt), "local/fetch_mt", str(recording))

    frames = LeRobotDataset("local/fetch_mt", root=recording).hf_dataset.with_format("numpy")
    positions, task_index = np.stack(frames[OBS_ENV_STATE]), np.asarray(frames["task_index"])
    first = np.asarray(frames["frame_index"]) == 0
    predicted = bias * std + mean  # what the head says, back in metres
    assert set(results) == {TASK_DESCRIPTIONS[t] for t in TASKS}
    for i, task in enumerate(TASKS):  # ctvam-record numbers tasks in the order given
        mine = task_index == i
        result = results[TASK_DESCRIPTIONS[task]]
        assert result["frames"] == mine.sum() and result["names"][0] == "block_x"
        np.testing.assert_allclose(result["rms"], np.sqrt(((predicted - positions[mine]) ** 2).mean(0)), rtol=1e-4)
        np.testing.assert_allclose(result["rms_first"], np.sqrt(((predicted - positions[mine & first]) ** 2).mean(0)), rtol=1e-4)
        np.testing.assert_allclose(result["std"], positions[mine].std(0), rtol=1e-4, atol=1e-6)
    assert "| push the block to the red target | goal_y |" in table(results)


def test_a_checkpoint_without_a_perception_head_is_refused(tmp_path):
    ckpt = write_fetch_checkpoint(tmp_path / "plain")
    with pytest.raises(ValueError, match="aux_target_key"):
        perception_errors(str(ckpt), "local/fetch_mt", str(tmp_path / "unused"))
