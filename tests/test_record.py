"""ctvam-record: a LeRobotDataset v3 that matches the live env, is reproducible and refuses to clobber."""

import os
import subprocess
from collections import Counter
import sys
from pathlib import Path

import draccus
import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_ctvam.envs.fetch import TASKS, FetchEnv
from lerobot_ctvam.envs.record import RecordConfig, observation_to_frame, record

SIZE = 32
EXTERNAL, GRIPPER = "observation.images.external", "observation.images.gripper"
ENV_ARGS = [f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}"]


def make_config(root: Path, *args: str) -> RecordConfig:
    return draccus.parse(RecordConfig, args=["--env.type=fetch", *ENV_ARGS, f"--root={root}", *args])


def config_error(root: Path, *args: str) -> ValueError:
    """The ValueError behind draccus' ParsingError for a rejected command line."""
    with pytest.raises(draccus.utils.ParsingError) as error:
        make_config(root, *args)
    assert isinstance(error.value.__cause__, ValueError)
    return error.value.__cause__


def episode_arrays(dataset: LeRobotDataset, key: str) -> np.ndarray:
    return np.stack(dataset.hf_dataset.with_format("numpy")[key])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[RecordConfig, Path]:
    root = tmp_path_factory.mktemp("rec") / "fetch_mt"
    cfg = make_config(root, "--tasks=reach,push,pick_and_place", "--episodes_per_task=2", "--seed=7", "--positions=true")
    record(cfg)
    return cfg, root


@pytest.mark.slow
def test_dataset_loads_with_both_views_state_action_and_tasks(recorded):
    cfg, root = recorded
    dataset = LeRobotDataset(cfg.repo_id, root=root)
    assert dataset.meta.total_episodes == 6 and dataset.fps == 25
    assert set(dataset.meta.camera_keys) == {EXTERNAL, GRIPPER} and dataset.meta.video_keys == []  # PNG frames
    assert dataset.features[OBS_ENV_STATE]["shape"] == (6,)
    assert dataset.features[OBS_STATE]["dtype"] == "float32" and dataset.features[OBS_STATE]["shape"] == (10,)
    assert dataset.features[ACTION]["dtype"] == "float32" and dataset.features[ACTION]["shape"] == (4,)
    assert set(dataset.meta.tasks.index) == {TASKS[t].description for t in ("reach", "push", "pick_and_place")}
    frame = dataset[len(dataset) - 1]
    for key in (EXTERNAL, GRIPPER):
        assert frame[key].shape == (3, SIZE, SIZE) and frame[key].dtype == torch.float32
        assert 0.0 <= frame[key].min() and frame[key].max() <= 1.0 and frame[key].std() > 0
    assert frame["task"] == TASKS["pick_and_place"].description


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_recorded_frames_match_the_live_env(recorded):
    """Replay episode 0 (push, first seed) in a live env: the same state, block and goal, and images."""
    cfg, root = recorded
    dataset = LeRobotDataset(cfg.repo_id, root=root)
    episodes = dataset.meta.episodes
    push = [i for i in range(len(episodes)) if episodes[i]["tasks"] == [TASKS["push"].description]]
    episode = episodes[push[0]]
    start, length = episode["dataset_from_index"], episode["length"]
    env = FetchEnv("push", **cfg.env.gym_kwargs)
    try:
        observation, _ = env.reset(seed=cfg.seed)
        for step in range(length):
            recorded_frame = dataset[start + step]
            live = observation_to_frame(observation, cfg.env)
            np.testing.assert_allclose(recorded_frame[OBS_STATE].numpy(), live[OBS_STATE], atol=1e-6)
            np.testing.assert_allclose(recorded_frame[OBS_ENV_STATE].numpy(), env.sim_state().positions, atol=1e-6)
            for key in (EXTERNAL, GRIPPER):  # PNG frames are lossless
                live_image = torch.from_numpy(live[key]).permute(2, 0, 1).float() / 255
                torch.testing.assert_close(recorded_frame[key], live_image, atol=1e-6, rtol=0, msg=f"{step} {key}")
            observation, *_ = env.step(recorded_frame[ACTION].numpy())
    finally:
        env.close()


def test_reach_records_a_block_where_push_draws_one_so_the_stats_describe_real_blocks(recorded):
    """Reach has no block. Zeros there made a mixed recording's block std ~0.5 m, so the normaliser squeezed
    the real blocks' spread to a sliver and the auxiliary loss could not place them within a centimetre."""
    cfg, root = recorded
    dataset = LeRobotDataset(cfg.repo_id, root=root)
    positions, tasks = episode_arrays(dataset, OBS_ENV_STATE), episode_arrays(dataset, "task_index")
    reach = tasks == dataset.meta.tasks.loc[TASKS["reach"].description, "task_index"]
    assert reach.any() and (~reach).any()
    env = FetchEnv("push", **cfg.env.gym_kwargs)
    try:
        env.reset(seed=0)
        centre, spread, rest_z = env._sim.initial_gripper_xpos[:2], env._sim.obj_range, env._sim.height_offset
    finally:
        env.close()
    assert np.all(np.abs(positions[reach, :2] - centre) <= spread)
    np.testing.assert_allclose(positions[reach, 2], rest_z, atol=2e-3)
    block_std = np.asarray(dataset.meta.stats[OBS_ENV_STATE]["std"][:2])
    assert np.all(block_std < spread), block_std  # the spread of real blocks, not of "block or no block"


@pytest.mark.slow
def test_same_seed_gives_the_same_dataset(recorded, tmp_path):
    cfg, root = recorded
    again = tmp_path / "again"
    record(make_config(again, "--tasks=reach,push,pick_and_place", "--episodes_per_task=2", "--seed=7"))
    first, second = LeRobotDataset(cfg.repo_id, root=root), LeRobotDataset(cfg.repo_id, root=again)
    for key in (OBS_STATE, ACTION, "episode_index", "task_index"):
        np.testing.assert_array_equal(episode_arrays(first, key), episode_arrays(second, key))


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_video_option_stores_the_cameras_as_video(tmp_path):
    root = tmp_path / "video"
    record(make_config(root, "--tasks=reach", "--episodes_per_task=1", "--video=true"))
    dataset = LeRobotDataset("local/fetch_mt", root=root)
    assert set(dataset.meta.video_keys) == {EXTERNAL, GRIPPER} and OBS_ENV_STATE not in dataset.features
    assert dataset[0][EXTERNAL].shape == (3, SIZE, SIZE)


def test_refuses_non_empty_directory_unless_overwrite(tmp_path):
    root = tmp_path / "busy"
    root.mkdir()
    (root / "notes.txt").write_text("keep me")
    assert "not empty" in str(config_error(root, "--tasks=reach", "--episodes_per_task=1"))
    record(make_config(root, "--tasks=reach", "--episodes_per_task=1", "--overwrite=true"))
    assert not (root / "notes.txt").exists()
    assert LeRobotDataset("local/fetch_mt", root=root).meta.total_episodes == 1


@pytest.mark.parametrize(
    "args, message",
    [
        (["--tasks=reach,fly"], "Unknown Fetch task"),
        (["--tasks=slide"], "No scripted expert"),
        (["--env.observation_height=0"], "observation height=0"),
        (["--episodes_per_task=0"], "episodes_per_task"),
        (["--tasks=reach", "--episodes={push: 3}"], "not among the recorded tasks"),
        (["--tasks=reach", "--episodes={reach: 0}"], "at least 1"),
        (["--action_noise=-0.1"], "cannot be negative"),
        (["--num_workers=0"], "num_workers"),
    ],
)
def test_bad_arguments_raise_value_error(tmp_path, args, message):
    assert message in str(config_error(tmp_path / "out", *args))


@pytest.mark.slow
def test_per_task_episode_counts(tmp_path):
    root = tmp_path / "counts"
    record(make_config(root, "--tasks=reach,push", "--episodes_per_task=1", "--episodes={reach: 3}"))
    dataset = LeRobotDataset("local/fetch_mt", root=root)
    names = dataset.meta.tasks.sort_values("task_index").index.tolist()
    task_of_episode = dict(zip(episode_arrays(dataset, "episode_index"), episode_arrays(dataset, "task_index"), strict=True))
    counts = Counter(names[t] for t in task_of_episode.values())
    assert counts == {TASKS["reach"].description: 3, TASKS["push"].description: 1}


@pytest.mark.slow
def test_cli_prints_a_clear_error(tmp_path):
    root = tmp_path / "busy"
    root.mkdir()
    (root / "x").write_text("")
    cli = str(Path(sys.executable).with_name("ctvam-record"))
    result = subprocess.run(
        [cli, "--env.type=fetch", f"--root={root}"], capture_output=True, text=True, env={**os.environ}, timeout=120
    )
    assert result.returncode != 0
    assert "not empty; pass --overwrite=true" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow
def test_parallel_recording_writes_the_same_dataset(recorded, tmp_path):
    """Two worker processes (tasks side by side), merged: the one-process dataset, frame for frame and in order."""
    cfg, root = recorded
    parallel = tmp_path / "parallel"
    record(make_config(parallel, "--tasks=reach,push,pick_and_place", "--episodes_per_task=2", "--seed=7",
                       "--positions=true", "--num_workers=2"))
    first, second = LeRobotDataset(cfg.repo_id, root=root), LeRobotDataset(cfg.repo_id, root=parallel)
    assert second.meta.total_episodes == 6 and second.meta.total_frames == first.meta.total_frames
    for key in (OBS_STATE, OBS_ENV_STATE, ACTION, "episode_index", "task_index", "index", "frame_index"):
        np.testing.assert_array_equal(episode_arrays(first, key), episode_arrays(second, key), err_msg=key)
    assert first.meta.tasks.equals(second.meta.tasks)
    for i in (0, len(first) // 2, len(first) - 1):
        for key in (EXTERNAL, GRIPPER):
            torch.testing.assert_close(first[i][key], second[i][key], atol=0, rtol=0)
    for key in (OBS_STATE, ACTION, EXTERNAL):
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(first.meta.stats[key][stat], second.meta.stats[key][stat], rtol=1e-5, atol=1e-6)
