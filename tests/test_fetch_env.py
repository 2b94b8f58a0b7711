"""The Fetch suite through LeRobot's own env machinery: registration, observations, errors, experts, lerobot-eval."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import env_to_policy_features, prepare_canonical_observation
from lerobot.utils.constants import ACTION, OBS_STATE

from conftest import write_fetch_checkpoint
import lerobot_ctvam  # noqa: F401  (registers --env.type=fetch)
from lerobot_ctvam.envs.configuration_fetch import FetchEnvConfig
from lerobot_ctvam.envs.fetch import MAX_IMAGE_SIZE, TASK_DESCRIPTIONS, FetchEnv
from lerobot_ctvam.envs.fetch_experts import PushExpert, run_expert_episode

SIZE = 32
EXTERNAL, GRIPPER = "observation.images.external", "observation.images.gripper"


def small_config(**kwargs) -> FetchEnvConfig:
    sizes = dict(observation_height=SIZE, observation_width=SIZE, visualization_height=SIZE, visualization_width=SIZE)
    return make_env_config("fetch", **{**sizes, **kwargs})


def test_fetch_is_registered_with_lerobot_features():
    assert EnvConfig.get_choice_class("fetch") is FetchEnvConfig
    cfg = FetchEnvConfig()
    assert cfg.fps == 25 and cfg.episode_length == 50
    features = env_to_policy_features(cfg)
    assert features[EXTERNAL].shape == (3, 96, 96)
    assert features[GRIPPER].shape == (3, 96, 96)
    assert features[OBS_STATE].shape == (10,)
    assert features[ACTION].shape == (4,)


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_multi_task_vector_envs_speak_lerobot():
    """LeRobot's make_env builds one vector env per task from FetchEnvConfig.sim_settings, with its own keys."""
    envs = make_env(small_config(task="reach,push"), n_envs=2, use_async_envs=False)
    try:
        assert list(envs) == ["reach", "push"]
        vec = envs["push"][0]
        obs, _ = vec.reset(seed=[0, 1])
        assert obs[EXTERNAL].shape == (2, SIZE, SIZE, 3) and obs[GRIPPER].dtype == np.uint8
        assert obs[OBS_STATE].shape == (2, 10) and obs[OBS_STATE].dtype == np.float32
        assert not np.array_equal(obs[EXTERNAL][0], obs[EXTERNAL][1])  # one seed per env
        batch = prepare_canonical_observation(obs)
        assert batch[EXTERNAL].shape == (2, 3, SIZE, SIZE) and batch[GRIPPER].shape == (2, 3, SIZE, SIZE)
        assert list(vec.call("task_description")) == ["push the block to the red target"] * 2
        assert list(vec.call("task")) == ["push"] * 2
        assert vec.call("_max_episode_steps")[0] == 50
        assert vec.metadata["render_fps"] == 25
        assert vec.descriptor.action_feature.names == ("dx", "dy", "dz", "gripper")
        _, _, _, _, info = vec.step(np.zeros((2, 4), dtype=np.float32))
        assert info["is_success"].shape == (2,)
    finally:
        for suite in envs.values():
            suite[0].close()


def test_same_seed_same_observation_and_state_hides_object():
    env = FetchEnv("push", SIZE, SIZE, SIZE, SIZE)
    try:
        first, _ = env.reset(seed=3)
        first_block = env.sim_state().object_pos
        first_step = env.step(np.array([0.5, -0.5, 0.2, 0.0], dtype=np.float32))[0]
        again, _ = env.reset(seed=3)
        again_step = env.step(np.array([0.5, -0.5, 0.2, 0.0], dtype=np.float32))[0]
        other, _ = env.reset(seed=4)
        assert not np.allclose(first_block, env.sim_state().object_pos)
        for view in ("external", "gripper"):
            np.testing.assert_array_equal(first["pixels"][view], again["pixels"][view])
            np.testing.assert_array_equal(first_step["pixels"][view], again_step["pixels"][view])
        np.testing.assert_array_equal(first_step["agent_pos"], again_step["agent_pos"])
        # Another seed moves the block and goal, which only the images show.
        assert not np.array_equal(first["pixels"]["external"], other["pixels"]["external"])
        np.testing.assert_allclose(first["agent_pos"], other["agent_pos"], atol=1e-6)
    finally:
        env.close()


def test_render_is_the_external_view_at_visualization_size():
    env = FetchEnv("reach", SIZE, SIZE, 48, 64)
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    finally:
        env.close()


def test_external_view_shows_the_success_region():
    """The goal is drawn at the success radius and the external camera frames the workspace."""
    env = FetchEnv("reach")
    try:
        red_pixels = []
        for seed in range(10):
            obs, _ = env.reset(seed=seed)
            rgb = obs["pixels"]["external"].astype(int)
            red_pixels.append(int(((rgb[..., 0] > 120) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)).sum()))
        # Fetch's own 2 cm marker seen by its own camera: a median of 20 px (5-35) over these seeds.
        assert np.median(red_pixels) > 60, red_pixels
        assert sum(p > 3 for p in red_pixels) >= 8, red_pixels
    finally:
        env.close()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(task="reach,fly"), "Unknown Fetch task"),
        (dict(task=""), "No Fetch task"),
        (dict(observation_height=0), "observation height=0"),
        (dict(observation_width=-8), "observation width=-8"),
        (dict(observation_height=MAX_IMAGE_SIZE + 1), "framebuffer"),
        (dict(visualization_width=MAX_IMAGE_SIZE * 4), "visualization width"),
        (dict(fps=30), "25 fps"),
        (dict(episode_length=0), "episode_length"),
    ],
)
def test_bad_config_raises_clear_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        small_config(**kwargs)


def test_bad_env_arguments_raise_value_error():
    with pytest.raises(ValueError, match="Unknown Fetch task"):
        FetchEnv("stack")
    with pytest.raises(ValueError, match="one task"):
        FetchEnv("reach,push")
    with pytest.raises(ValueError, match="observation height"):
        FetchEnv("reach", observation_height=0)


@pytest.mark.slow  # seconds: kept out of the fast loop
@pytest.mark.parametrize("task", ["reach", "push", "pick_and_place"])
def test_expert_solves_a_few_seeds(task):
    env = FetchEnv(task, 8, 8, 8, 8)
    try:
        results = [run_expert_episode(env, seed) for seed in range(3)]
    finally:
        env.close()
    assert all(success for _, success in results)
    for steps, _ in results:
        actions = np.stack([action for _, action, _ in steps])
        assert actions.dtype == np.float32 and np.abs(actions).max() <= 1.0


@pytest.mark.slow
def test_lerobot_eval_reports_each_task_with_videos(tmp_path):
    """lerobot-eval itself, with an untrained CT-VAM: per-task and overall success, and videos."""
    out = tmp_path / "eval"
    tasks = [TASK_DESCRIPTIONS["reach"], TASK_DESCRIPTIONS["pick_and_place"]]
    checkpoint = write_fetch_checkpoint(tmp_path / "ckpt", image=SIZE, tasks=tasks)
    cmd = [
        str(Path(sys.executable).with_name("lerobot-eval")),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=fetch",
        "--env.task=reach,pick_and_place",
        "--env.episode_length=4",
        f"--env.observation_height={SIZE}",
        f"--env.observation_width={SIZE}",
        f"--env.visualization_height={SIZE}",
        f"--env.visualization_width={SIZE}",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert set(info["per_group"]) == {"reach", "pick_and_place"}
    assert info["overall"]["n_episodes"] == 2
    for path in info["overall"]["video_paths"]:
        assert Path(path).is_file()
    assert len(info["overall"]["video_paths"]) == 2


def test_reset_never_starts_solved_and_a_seed_still_names_one_start():
    """gymnasium-robotics puts the push block inside the goal region for about one seed in seven;
    those starts are drawn again from the seeded generator, so success counts only real pushes."""
    env = FetchEnv("push", SIZE, SIZE, SIZE, SIZE)
    try:
        env.reset(seed=0)  # builds the simulator
        raw_solved = []
        for seed in range(40):
            obs, _ = env._sim.reset(seed=seed)
            if env._sim._is_success(obs["achieved_goal"], obs["desired_goal"]):
                raw_solved.append(seed)
        assert raw_solved, "seeds 0..39 hold no solved Fetch start; pick a wider range"
        for seed in range(40):
            _, info = env.reset(seed=seed)
            start = env.sim_state()
            assert np.linalg.norm(start.object_pos - start.goal) >= env._sim.distance_threshold
            assert (info["resampled_starts"] > 0) == (seed in raw_solved)
        env.reset(seed=raw_solved[0])
        first = env.sim_state()
        env.reset(seed=raw_solved[0])
        again = env.sim_state()
        np.testing.assert_array_equal(first.object_pos, again.object_pos)
        np.testing.assert_array_equal(first.goal, again.goal)
    finally:
        env.close()


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_dart_noise_moves_the_episode_but_labels_stay_the_experts():
    env = FetchEnv("push", 8, 8, 8, 8)
    try:
        clean, _ = run_expert_episode(env, seed=3)
        noisy, _ = run_expert_episode(env, seed=3, action_noise=0.15)
        again, _ = run_expert_episode(env, seed=3, action_noise=0.15)
    finally:
        env.close()
    grips = lambda steps: np.stack([state.grip_pos for _, _, state in steps])  # noqa: E731
    assert len(noisy) != len(clean) or np.abs(grips(noisy) - grips(clean)).max() > 1e-3  # noise was executed
    np.testing.assert_array_equal(grips(noisy), grips(again))  # seeded by the episode seed
    expert = PushExpert()
    for _, action, state in noisy:  # every label is what the expert does in the state it was recorded in
        np.testing.assert_array_equal(action, expert(state))


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_position_noise_blurs_what_the_expert_sees_not_the_recorded_state():
    env = FetchEnv("push", 8, 8, 8, 8)
    try:
        steps, _ = run_expert_episode(env, seed=3, position_noise=0.02)
        env.reset(seed=3)
        start = env.sim_state()
    finally:
        env.close()
    np.testing.assert_array_equal(steps[0][2].object_pos, start.object_pos)  # recorded states are the true ones
    expert = PushExpert()
    acted_on_noise = [not np.array_equal(action, expert(state)) for _, action, state in steps]
    assert sum(acted_on_noise) >= len(steps) // 2  # the actions answer a noisy block position


@pytest.mark.slow
def test_importing_the_plugin_loads_no_simulator():
    """LeRobot imports every installed plugin in every process: registering the env must stay light."""
    script = (
        "import os, sys; import lerobot_ctvam; "
        "from lerobot.envs.configs import EnvConfig; EnvConfig.get_choice_class('fetch'); "
        "print(sorted(m for m in ('mujoco', 'gymnasium_robotics') if m in sys.modules), os.environ.get('MUJOCO_GL'))"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[] None" and proc.stderr == ""
