"""Shared fixtures: a tiny LeRobot dataset written with LeRobotDataset.create, and tiny CT-VAM configs."""

import atexit
import os
import shutil
import signal
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# LeRobot's home (where CT-VAM keeps converted OpenVINO graphs) is the test session's own, not the user's.
os.environ["HF_LEROBOT_HOME"] = tempfile.mkdtemp(prefix="ctvam-tests-home-")
atexit.register(shutil.rmtree, os.environ["HF_LEROBOT_HOME"], ignore_errors=True)

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.envs.fetch_spec import ACTION_NAMES, STATE_NAMES, TASK_DESCRIPTIONS
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

PRIMARY = "observation.images.front"
WRIST = "observation.images.wrist"
TASKS = ["reach the target", "push the block", "pick up the block"]
IMAGE = 32
STATE_DIM = 6
ACTION_DIM = 4

# A CT-VAM small enough for unit tests: 32 px images, 8 px patches, width 32.
TINY = dict(
    preset="small",
    device="cpu",
    # Eager torch, not the default "auto": auto's measurement converts OpenVINO graphs (seconds) at every
    # first chunk; tests/test_backend_choice.py tests auto itself.
    inference_backend="torch",
    image_size=IMAGE,
    backbone_hidden_size=32,
    backbone_num_layers=2,
    backbone_num_heads=2,
    backbone_intermediate_size=64,
    backbone_patch_size=8,
    visual_layers=[1, 2],
    dim_model=32,
    n_heads=4,
    dim_feedforward=64,
    num_action_queries=8,
    chunk_size=8,
    n_action_steps=8,
    # The paper's sampling from the noise itself (the small preset starts at its mean): the tests compare
    # chunks sampled from given noise, which a scale of 0 would leave out.
    inference_noise_scale=1.0,
)


def default_sigint() -> None:
    """A child of a process that ignores SIGINT (a CI runner, a background shell) inherits the ignore, and
    Python then leaves it ignored: give the child the default, as a terminal would, so that Ctrl-C (SIGINT)
    reaches it (a subprocess preexec_fn)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def tiny_config(cameras=(PRIMARY, WRIST), **overrides) -> CTVAMConfig:
    features = {key: PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)) for key in cameras}
    features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    kwargs = {**TINY, "tasks": list(TASKS), **overrides}
    return CTVAMConfig(
        input_features=features, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}, **kwargs
    )


def tiny_batch(config: CTVAMConfig, batch_size: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """A preprocessed-looking training batch (images normalised, actions in [-1, 1], task ids)."""
    g = torch.Generator().manual_seed(seed)
    t = config.n_obs_steps
    time = (t,) if t > 1 else ()
    batch = {
        key: torch.randn(batch_size, *time, 3, config.image_size, config.image_size, generator=g)
        for key in config.image_features
    }
    batch[OBS_STATE] = torch.randn(batch_size, *time, STATE_DIM, generator=g)
    horizon = len(config.action_delta_indices)  # the chunk, and the plan target's actions after it
    batch[ACTION] = torch.rand(batch_size, horizon, ACTION_DIM, generator=g) * 2 - 1
    batch["action_is_pad"] = torch.zeros(batch_size, horizon, dtype=torch.bool)
    batch["observation.task_id"] = torch.arange(batch_size) % len(config.tasks)
    return batch


def write_dataset(
    root,
    repo_id="local/tiny",
    episodes=6,
    frames=12,
    image=48,
    seed=0,
    cameras=(PRIMARY, WRIST),
    state_dim=STATE_DIM,
    action_dim=ACTION_DIM,
    tasks=TASKS,
) -> LeRobotDataset:
    """Cameras, state, action, task strings; smooth random motion so the data is learnable."""
    rng = np.random.default_rng(seed)
    features = {key: {"dtype": "image", "shape": (image, image, 3), "names": ["height", "width", "channels"]} for key in cameras}
    features[OBS_STATE] = {"dtype": "float32", "shape": (state_dim,), "names": [f"s{i}" for i in range(state_dim)]}
    features[ACTION] = {"dtype": "float32", "shape": (action_dim,), "names": [f"a{i}" for i in range(action_dim)]}
    ds = LeRobotDataset.create(repo_id, fps=25, features=features, root=root, use_videos=False)
    moved = min(state_dim, action_dim)
    for ep in range(episodes):
        task = tasks[ep % len(tasks)]
        state = rng.uniform(-1, 1, state_dim).astype(np.float32)
        for _ in range(frames):
            action = np.tanh(np.resize(state, action_dim) + rng.normal(0, 0.1, action_dim)).astype(np.float32)
            frame = {key: rng.integers(0, 255, (image, image, 3), dtype=np.uint8) for key in cameras}
            ds.add_frame({**frame, OBS_STATE: state.copy(), ACTION: action, "task": task})
            state[:moved] += 0.1 * action[:moved]
        ds.save_episode()
    ds.finalize()
    return ds


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    write_dataset(root)
    return root


def write_fetch_checkpoint(path: Path, task: str = "reach", image: int = IMAGE, **overrides) -> Path:
    """A tiny, untrained CT-VAM for the Fetch suite's keys (one task), saved with its processors as
    lerobot-train saves them."""
    features = {
        f"observation.images.{view}": PolicyFeature(FeatureType.VISUAL, (3, image, image)) for view in ("external", "gripper")
    }
    features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),))
    config = CTVAMConfig(
        input_features=features,
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (len(ACTION_NAMES),))},
        **{**TINY, "image_size": image, "tasks": [TASK_DESCRIPTIONS[task]], **overrides},
    )
    torch.manual_seed(0)
    policy = CTVAMPolicy(config)
    stats = {
        OBS_STATE: {"mean": torch.zeros(len(STATE_NAMES)), "std": torch.ones(len(STATE_NAMES))},
        ACTION: {"min": -torch.ones(len(ACTION_NAMES)), "max": torch.ones(len(ACTION_NAMES))},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path
