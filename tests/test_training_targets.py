"""Features of a recording that are no policy input: the aux target (a training target) and anything else
but the cameras and the state are left out of the checkpoint's input features, so that LeRobot's
lerobot-eval and lerobot-rollout admit checkpoints trained on a recording with the block and goal positions
(ctvam-record --positions=true), and checkpoints saved when those were input features."""

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import NormalizerProcessorStep
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from conftest import TINY, tiny_config
from lerobot_ctvam.envs.fetch_spec import ACTION_NAMES, STATE_NAMES, TASK_DESCRIPTIONS
from lerobot_ctvam.envs.record import RecordConfig, record
from lerobot_ctvam.fingerprint import fingerprint_of
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

BIN = Path(sys.executable).parent
SIZE = TINY["image_size"]
CAMERAS = ("observation.images.external", "observation.images.gripper")
ENV_STATE = PolicyFeature(FeatureType.ENV, (6,))
TINY_FLAGS = [
    f"--policy.{k}=" + (f"[{','.join(map(str, v))}]" if isinstance(v, list) else str(v)) for k, v in TINY.items() if k != "device"
]


def env_state_stats(dim: int = 6) -> dict:
    return {"mean": torch.linspace(-1, 1, dim), "std": torch.linspace(0.5, 2, dim)}


def test_the_aux_target_is_a_training_target_normalised_as_before():
    config = tiny_config(aux_target_key=OBS_ENV_STATE)
    config.input_features[OBS_ENV_STATE] = ENV_STATE  # as make_policy sets a dataset's features
    before = {**config.input_features, **config.output_features}
    policy = CTVAMPolicy(config)
    assert OBS_ENV_STATE not in config.input_features and config.aux_target_feature == ENV_STATE
    assert policy.model.perception is not None
    assert fingerprint_of(config)["features"] == {k: list(before[k].shape) for k in sorted(before)}

    stats = {OBS_ENV_STATE: env_state_stats(), OBS_STATE: env_state_stats(), ACTION: {"min": -torch.ones(4), "max": torch.ones(4)}}
    pre, _ = make_pre_post_processors(config, dataset_stats=stats)
    raw = {key: torch.rand(2, 3, SIZE, SIZE) for key in config.image_features}
    raw[OBS_STATE], raw[OBS_ENV_STATE] = torch.randn(2, 6), torch.randn(2, 6)
    raw["task"] = config.tasks[:2]
    # The normaliser of the target as an input feature (before the split): the same numbers.
    as_input = NormalizerProcessorStep(features=before, norm_map=config.normalization_mapping, stats=stats)
    expected = as_input({"observation": {OBS_ENV_STATE: raw[OBS_ENV_STATE]}})["observation"][OBS_ENV_STATE]
    torch.testing.assert_close(pre(raw)[OBS_ENV_STATE], expected, rtol=0, atol=0)


def test_features_the_policy_does_not_use_are_left_out_with_a_note(caplog):
    config = tiny_config()
    config.input_features[OBS_ENV_STATE] = ENV_STATE
    with caplog.at_level(logging.INFO):
        policy = CTVAMPolicy(config)
    assert OBS_ENV_STATE not in config.input_features and config.ignored_features == {OBS_ENV_STATE: ENV_STATE}
    assert policy.model.perception is None and OBS_ENV_STATE in caplog.text


def fetch_checkpoint(path: Path, aux: bool) -> Path:
    """A tiny untrained Fetch CT-VAM built from a recording's features with the positions among them."""
    features = {key: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for key in CAMERAS}
    features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),))
    features[OBS_ENV_STATE] = ENV_STATE
    config = tiny_config(
        cameras=(), tasks=[TASK_DESCRIPTIONS["push"]], aux_target_key=OBS_ENV_STATE if aux else None
    )
    config.input_features = features
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (len(ACTION_NAMES),))}
    policy = CTVAMPolicy(config)
    stats = {
        OBS_STATE: {"mean": torch.zeros(len(STATE_NAMES)), "std": torch.ones(len(STATE_NAMES))},
        OBS_ENV_STATE: env_state_stats(),
        ACTION: {"min": -torch.ones(len(ACTION_NAMES)), "max": torch.ones(len(ACTION_NAMES))},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


def as_saved_before_the_split(path: Path) -> Path:
    """Rewrite a checkpoint as releases before the split saved it: the positions among the input features
    (of the config and of the normaliser), no aux_target_feature nor ignored_features."""
    config_file = path / "config.json"
    config = json.loads(config_file.read_text())
    ignored = config.pop("ignored_features", {})
    target = config.pop("aux_target_feature", None) or ignored.get(OBS_ENV_STATE) or config["input_features"][OBS_ENV_STATE]
    config["input_features"][OBS_ENV_STATE] = target
    config_file.write_text(json.dumps(config, indent=4))
    pre_file = path / "policy_preprocessor.json"
    pre = json.loads(pre_file.read_text())
    for step in pre["steps"]:
        if step.get("registry_name") == "normalizer_processor":
            step["config"]["features"][OBS_ENV_STATE] = target
    pre_file.write_text(json.dumps(pre, indent=2))
    return path


@pytest.mark.parametrize("aux", [True, False], ids=["aux", "pixels"])
def test_a_checkpoint_saved_with_the_positions_as_inputs_loads_and_acts(tmp_path, aux):
    path = as_saved_before_the_split(fetch_checkpoint(tmp_path / "ckpt", aux))
    config = PreTrainedConfig.from_pretrained(path)  # what lerobot-eval checks against the sim
    assert sorted(config.input_features) == sorted([*CAMERAS, OBS_STATE])
    assert (config.aux_target_feature, config.ignored_features) == ((ENV_STATE, {}) if aux else (None, {OBS_ENV_STATE: ENV_STATE}))
    policy = CTVAMPolicy.from_pretrained(path)  # the weights' fingerprint digest and the preprocessor's match
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    observation = {key: torch.rand(1, 3, SIZE, SIZE) for key in CAMERAS}
    observation[OBS_STATE] = torch.zeros(1, len(STATE_NAMES))
    action = post(policy.select_action(pre({**observation, "task": [TASK_DESCRIPTIONS["push"]]})))
    assert action.shape == (1, len(ACTION_NAMES)) and torch.isfinite(action).all()


# ----- end to end: a tiny --positions=true recording, lerobot-train, lerobot-eval, lerobot-rollout ----------


def run(command: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([str(BIN / command), *args], capture_output=True, text=True, env=env, timeout=timeout)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return result


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("targets") / "data"
    record(draccus.parse(RecordConfig, args=[
        "--env.type=fetch", f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}", f"--root={root}",
        "--tasks=reach,push", "--episodes_per_task=1", "--positions=true", "--seed=0",
    ]))  # fmt: skip
    return root


@pytest.fixture(scope="module")
def trained(recording, tmp_path_factory):
    """A checkpoint trained with lerobot-train (2 steps) on the recording: with the aux target and without."""
    def train(aux: bool) -> Path:
        out = tmp_path_factory.mktemp("train") / "run"
        run(
            "lerobot-train", "--policy.type=ctvam", *TINY_FLAGS, "--policy.push_to_hub=false",
            *([f"--policy.aux_target_key={OBS_ENV_STATE}"] if aux else []),
            "--dataset.repo_id=local/fetch_mt", f"--dataset.root={recording}", f"--output_dir={out}",
            "--steps=2", "--save_freq=2", "--batch_size=4", "--num_workers=0", "--trackio.enable=false",
        )  # fmt: skip
        return out / "checkpoints" / "last" / "pretrained_model"

    return {"aux": train(True), "pixels": train(False)}


def readme_eval(checkpoint: Path, out: Path, task: str = "reach,push") -> dict:
    """The README's lerobot-eval line, with tiny episodes and images."""
    run(
        "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=fetch", f"--env.task={task}",
        "--eval.n_episodes=1", "--eval.batch_size=1", "--env.episode_length=4",
        f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}",
        f"--env.visualization_height={SIZE}", f"--env.visualization_width={SIZE}", f"--output_dir={out}",
    )  # fmt: skip
    return json.loads((out / "eval_info.json").read_text())


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("variant", ["aux", "pixels"])
def test_lerobot_eval_runs_the_readme_command_on_checkpoints_trained_on_positions(trained, tmp_path, variant):
    config = json.loads((trained[variant] / "config.json").read_text())
    assert OBS_ENV_STATE not in config["input_features"]
    if variant == "aux":
        assert config["aux_target_feature"] == {"type": "ENV", "shape": [6]}
    else:
        assert config["aux_target_feature"] is None and OBS_ENV_STATE in config["ignored_features"]
    info = readme_eval(trained[variant], tmp_path / "eval")
    assert set(info["per_group"]) == {"reach", "push"} and info["overall"]["n_episodes"] == 2


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_lerobot_eval_runs_on_a_checkpoint_saved_with_the_positions_as_inputs(trained, tmp_path):
    old = as_saved_before_the_split(Path(shutil.copytree(trained["aux"], tmp_path / "old")))
    info = readme_eval(old, tmp_path / "eval", task="reach")
    assert info["overall"]["n_episodes"] == 1


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("variant", ["aux", "pixels"])
def test_lerobot_rollout_drives_the_simulated_robot_with_checkpoints_trained_on_positions(trained, tmp_path, variant):
    results = tmp_path / "results.json"
    run(
        "lerobot-rollout", "--robot.type=fetch_sim", f"--robot.image_size={SIZE}", "--robot.episode_length=8", "--robot.fps=10",
        f"--robot.results_path={results}", f"--robot.calibration_dir={tmp_path / 'calibration'}",
        f"--policy.path={trained[variant]}", "--inference.type=sync", f"--task={TASK_DESCRIPTIONS['push']}",
        "--fps=10", "--duration=2", "--device=cpu", "--return_to_initial_position=false", "--play_sounds=false",
    )  # fmt: skip
    assert json.loads(results.read_text())["summary"]["steps"] > 0
