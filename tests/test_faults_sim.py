"""The sims under bad commands: FetchEnv and fetch_sim refuse NaN, inf, text and out-of-order calls by name."""

import numpy as np
import pytest
from lerobot.robots.utils import make_robot_from_config

from lerobot_ctvam.envs.config_fetch_sim import FetchSimConfig
from lerobot_ctvam.envs.fetch import FetchEnv
from lerobot_ctvam.envs.fetch_sim import ROBOT_ACTION_NAMES

SIZE = 32
COMMAND = dict.fromkeys(ROBOT_ACTION_NAMES, 0.0)


@pytest.fixture
def env():
    env = FetchEnv("push", SIZE, SIZE, SIZE, SIZE)
    yield env
    env.close()


def test_step_before_reset_and_after_close_are_named(env):
    with pytest.raises(RuntimeError, match=r"FetchEnv.step\(\) before reset\(\)"):
        env.step(np.zeros(4))
    env.reset(seed=0)
    env.step(np.zeros(4))
    env.close()
    with pytest.raises(RuntimeError, match=r"FetchEnv.step\(\) after close\(\)"):
        env.step(np.zeros(4))
    with pytest.raises(RuntimeError, match=r"FetchEnv.sim_state\(\) after close\(\)"):
        env.sim_state()
    env.reset(seed=0)  # a closed env opens again at reset, as at the first one
    env.step(np.zeros(4))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_action_is_refused_and_the_gripper_stays(env, bad):
    env.reset(seed=0)
    before = env.sim_state().grip_pos
    with pytest.raises(ValueError, match="Fetch actions must be finite"):
        env.step(np.array([bad, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(env.sim_state().grip_pos, before)  # before: a NaN moved it 0.9 m


def test_a_non_numeric_action_is_named(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Fetch actions are 4 numbers .* got \['up', 0, 0, 0\]"):
        env.step(["up", 0, 0, 0])


@pytest.fixture
def robot(tmp_path):
    robot = make_robot_from_config(FetchSimConfig(image_size=SIZE, calibration_dir=tmp_path / "calibration"))
    robot.connect()
    yield robot
    robot.disconnect()


@pytest.mark.parametrize("bad", [float("inf"), float("-inf"), float("nan")])
def test_fetch_sim_refuses_non_finite_commands_instead_of_clipping_them(robot, bad):
    with pytest.raises(ValueError, match="non-finite action"):  # before: +inf ran as a full-speed 1.0
        robot.send_action({**COMMAND, "x.vel": bad})
    assert robot._episode["steps"] == 0


def test_fetch_sim_names_a_non_numeric_command(robot):
    with pytest.raises(ValueError, match=r"fetch_sim action 'y.vel' must be a number, got 'fast'"):
        robot.send_action({**COMMAND, "y.vel": "fast"})
