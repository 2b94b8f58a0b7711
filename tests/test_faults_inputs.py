"""Bad input and edited checkpoints: a clear error naming the key, file or argument, never a silent remap;
and the policy's silent cases (batch-size change, a state far off its training range) made visible."""

import json
import logging
import shutil

import numpy as np
import pytest
import torch
from conftest import IMAGE, PRIMARY, STATE_DIM, TASKS, WRIST, tiny_batch, tiny_config
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import load_file, save_file

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.processor_ctvam import TaskIdProcessorStep

STATS = {
    OBS_STATE: {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
    ACTION: {"min": -torch.ones(4), "max": torch.ones(4)},
}
STATS_FILE = "policy_preprocessor_step_5_normalizer_processor.safetensors"


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "ctvam"
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config())
    pre, post = make_pre_post_processors(policy.config, dataset_stats=STATS)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


@pytest.fixture
def checkpoint(saved, tmp_path):
    return shutil.copytree(saved, tmp_path / "ckpt")


@pytest.fixture(scope="module")
def loaded(saved):
    policy = CTVAMPolicy.from_pretrained(saved)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(saved))
    return policy, pre


def raw(batch_size=2, state=None, task=TASKS[1]):
    return {
        PRIMARY: torch.rand(batch_size, 3, IMAGE, IMAGE),
        WRIST: torch.rand(batch_size, 3, IMAGE, IMAGE),
        OBS_STATE: torch.randn(batch_size, STATE_DIM) if state is None else state,
        "task": [task] * batch_size,
    }


# ----- edited checkpoints (issue 35.2) ---------------------------------------------------------------


def reorder_step_tasks(checkpoint):
    path = checkpoint / "policy_preprocessor.json"
    saved = json.loads(path.read_text())
    for step in saved["steps"]:
        if step["registry_name"] == "ctvam_task_id":
            step["config"]["tasks"] = step["config"]["tasks"][::-1]  # the fingerprint is left as it was
    path.write_text(json.dumps(saved))


def test_a_preprocessor_whose_task_list_alone_was_reordered_is_refused(checkpoint):
    reorder_step_tasks(checkpoint)
    both = rf"task vocabulary \[{TASKS[2]!r}, {TASKS[1]!r}, {TASKS[0]!r}\] \(the policy's, in id order: \[{TASKS[0]!r}"
    with pytest.raises(ValueError, match=both):
        CTVAMPolicy.from_pretrained(checkpoint)
    # The processors alone: LeRobot builds the step from the JSON.
    with pytest.raises(ValueError, match=r"maps the tasks \['pick up the block', .*checkpoint whose tasks are \['reach"):
        make_pre_post_processors(tiny_config(), pretrained_path=str(checkpoint))


def test_a_step_hands_the_policy_the_task_list_it_maps_with(loaded):
    policy, pre = loaded
    step = next(s for s in pre.steps if isinstance(s, TaskIdProcessorStep))
    original = step.tasks
    step.tasks = original[::-1]  # edited after construction: the ids now differ from the policy's
    try:
        with pytest.raises(ValueError, match="does not belong to this CT-VAM policy: .*task vocabulary"):
            policy.select_action(pre(raw()))
    finally:
        step.tasks = original
        policy.reset()


def test_weights_without_a_digest_are_refused_unless_allowed(checkpoint):
    weights = checkpoint / "model.safetensors"
    tensors = load_file(weights)
    del tensors["fingerprint_digest"]
    save_file(tensors, weights, metadata={"format": "pt"})
    with pytest.raises(ValueError, match="carry no fingerprint_digest.*allow_missing_fingerprint=True"):
        CTVAMPolicy.from_pretrained(checkpoint)
    policy = CTVAMPolicy.from_pretrained(checkpoint, allow_missing_fingerprint=True)
    assert policy.config.tasks == TASKS


# ----- files and paths (issue 35.4) ------------------------------------------------------------------


def test_invalid_json_in_config_names_the_file(checkpoint):
    config = checkpoint / "config.json"
    config.write_text(config.read_text()[:-20])
    with pytest.raises(ValueError, match=rf"{config} is not a valid JSON policy config"):
        CTVAMPolicy.from_pretrained(checkpoint)


def test_a_config_of_another_policy_type_is_named(checkpoint):
    config = checkpoint / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "type": "act"}))
    with pytest.raises(ValueError, match=rf"{config} is the config of policy type 'act', not of a CT-VAM"):
        CTVAMPolicy.from_pretrained(checkpoint)


@pytest.mark.parametrize("path", ["/no/such/ctvam", "outputs/train/none/checkpoints/last/pretrained_model", "./ctvam"])
def test_a_missing_local_path_is_not_reported_as_a_repo_id(path):
    with pytest.raises(FileNotFoundError, match=f"No CT-VAM checkpoint at {path}: there is no such directory"):
        CTVAMPolicy.from_pretrained(path)


def test_a_truncated_statistics_file_is_named(checkpoint):
    stats = checkpoint / STATS_FILE
    stats.write_bytes(stats.read_bytes()[:100])
    with pytest.raises(ValueError, match=rf"Cannot read {stats} \(the normalizer_processor statistics"):
        CTVAMPolicy.from_pretrained(checkpoint)
    with pytest.raises(ValueError, match=rf"Cannot read {stats}"):
        make_pre_post_processors(tiny_config(), pretrained_path=str(checkpoint))


# ----- batches (issue 35.4) --------------------------------------------------------------------------


def test_a_state_of_another_size_names_the_key_and_both_sizes(loaded):
    _, pre = loaded
    with pytest.raises(ValueError, match=r"'observation.state' has shape \(2, 7\): 7 values per frame, .*trained on 6"):
        pre(raw(state=torch.randn(2, STATE_DIM + 1)))


def test_a_numpy_state_is_named(loaded):
    _, pre = loaded
    with pytest.raises(TypeError, match=r"'observation.state' is a numpy.ndarray.*torch.from_numpy"):
        pre(raw(state=np.zeros((2, STATE_DIM), dtype=np.float32)))


def test_an_empty_batch_is_named(loaded):
    policy, pre = loaded
    with pytest.raises(ValueError, match=r"The batch is empty: 'observation.state' has shape \(0, 6\)"):
        pre(raw(batch_size=0))
    batch = {k: v[:0] for k, v in tiny_batch(policy.config, batch_size=2).items()}
    with pytest.raises(ValueError, match="empty batch"):
        policy.select_action(batch)


def test_keys_with_different_batch_sizes_are_named():
    policy = CTVAMPolicy(tiny_config())
    batch = tiny_batch(policy.config, batch_size=2)
    batch[WRIST] = torch.randn(3, 3, IMAGE, IMAGE)
    with pytest.raises(ValueError, match=rf"different batch sizes .*'{WRIST}': 3.*'observation.state': 2"):
        policy.select_action(batch)
    batch = tiny_batch(policy.config, batch_size=2)
    batch[OBS_STATE] = batch[OBS_STATE].numpy()
    with pytest.raises(TypeError, match=r"must be torch tensors; \{'observation.state': 'ndarray'\}"):
        policy.select_action(batch)


# ----- silent cases made visible (issue 35.5) --------------------------------------------------------


def test_a_batch_size_change_without_reset_starts_a_new_episode(caplog):
    policy = CTVAMPolicy(tiny_config())
    one = {k: v for k, v in tiny_batch(policy.config, batch_size=1).items() if k not in (ACTION, "action_is_pad")}
    two = {k: v for k, v in tiny_batch(policy.config, batch_size=2).items() if k not in (ACTION, "action_is_pad")}
    assert policy.select_action(one).shape == (1, 4)
    with caplog.at_level(logging.WARNING, logger="lerobot_ctvam.modeling_ctvam"):
        assert policy.select_action(two).shape == (2, 4)  # before: (1, 4), the batch-1 queue's next action
        assert policy.predict_action_chunk(one).shape == (1, 8, 4)
    assert [r.getMessage()[:42] for r in caplog.records] == ["CT-VAM got a batch of 2 after batches of 1", "CT-VAM got a batch of 1 after batches of 2"]


def test_a_state_far_outside_the_training_range_is_warned_once_per_episode(caplog):
    policy = CTVAMPolicy(tiny_config())
    batch = {k: v for k, v in tiny_batch(policy.config, batch_size=1).items() if k not in (ACTION, "action_is_pad")}
    far = {**batch, OBS_STATE: batch[OBS_STATE] * 1000}

    def warnings():
        return [r for r in caplog.records if "far outside its training range" in r.getMessage()]

    with caplog.at_level(logging.WARNING, logger="lerobot_ctvam.modeling_ctvam"):
        policy.select_action(batch)
        assert not warnings()
        for _ in range(3):
            policy.select_action(far)
        assert len(warnings()) == 1 and "|x| = " in warnings()[0].getMessage()
        policy.reset()
        policy.select_action(far)
        assert len(warnings()) == 2
