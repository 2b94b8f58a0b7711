"""--robot.type=fetch_sim: the Fetch suite as a LeRobot robot, alone and under lerobot-rollout (sync and RTC)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot.robots.utils import episode_ended, make_robot_from_config, start_episode

from conftest import write_fetch_checkpoint
from lerobot_ctvam.envs.config_fetch_sim import FetchSimConfig
from lerobot_ctvam.envs.fetch_sim import ROBOT_ACTION_NAMES, ROBOT_STATE_NAMES

pytestmark = pytest.mark.slow  # lerobot-rollout on the simulated robot

ROLLOUT = str(Path(sys.executable).with_name("lerobot-rollout"))
IMAGE = 32
COMMAND = dict.fromkeys(ROBOT_ACTION_NAMES, 0.0)


def make_robot(tmp_path, **overrides):
    config = FetchSimConfig(image_size=IMAGE, calibration_dir=tmp_path / "calibration", **overrides)
    return make_robot_from_config(config)  # LeRobot's own lookup of a plugin robot


@pytest.mark.timeout(120)
def test_the_sim_keeps_real_time_and_holds_when_no_command_comes(tmp_path):
    robot = make_robot(tmp_path, episode_length=10, results_path=tmp_path / "results.json")
    robot.connect()
    obs = robot.get_observation()
    assert list(obs) == [*ROBOT_STATE_NAMES, "external", "gripper"] == list(robot.observation_features)
    assert obs["external"].shape == obs["gripper"].shape == (IMAGE, IMAGE, 3) and obs["external"].dtype == np.uint8
    start_z = obs["grip_z.pos"]
    for _ in range(3):
        assert robot.send_action({**COMMAND, "z.vel": 1.0}) == {**COMMAND, "z.vel": 1.0}
    assert robot.get_observation()["grip_z.pos"] > start_z + 0.05  # 3 steps up at 5 cm per step, less lag
    time.sleep(0.4)  # 10 periods without a command: the arm holds while the sim goes on, to the episode's end
    robot.get_observation()
    robot.disconnect()
    (episode,) = json.loads((tmp_path / "results.json").read_text())["episodes"]
    assert (episode["seed"], episode["steps"], episode["held_steps"]) == (0, 10, 7)


def test_an_ended_episode_ignores_commands_until_lerobot_starts_the_next(tmp_path):
    robot = make_robot(tmp_path, episode_length=2)
    robot.connect()
    assert episode_ended(robot) is False
    for _ in range(5):  # two finish episode 1, three come after its end
        robot.send_action(COMMAND)
    assert episode_ended(robot)
    time.sleep(0.3)  # the scene is set up again: no robot time passes
    start_episode(robot)  # as lerobot-rollout does (then it resets its inference engine)
    assert not episode_ended(robot)
    for _ in range(2):
        robot.send_action(COMMAND)
    robot.disconnect()
    assert [(e["seed"], e["steps"], e["held_steps"]) for e in robot.episodes] == [(0, 2, 0), (1, 2, 0)]


def test_bad_commands_are_refused(tmp_path):
    robot = make_robot(tmp_path)
    robot.connect()
    try:
        with pytest.raises(KeyError, match="return_to_initial_position=false"):
            robot.send_action({"grip_x.pos": 1.3, "grip_y.pos": 0.7})  # LeRobot's return-to-home
        with pytest.raises(KeyError, match="gripper.pos"):
            robot.send_action({"x.vel": 0.0, "y.vel": 0.0, "z.vel": 0.0})
        with pytest.raises(ValueError, match="non-finite"):
            robot.send_action({**COMMAND, "x.vel": float("nan")})
    finally:
        robot.disconnect()
    with pytest.raises(ValueError, match="one task"):
        FetchSimConfig(task="reach,push")


@pytest.mark.timeout(300)
# Every inpainting is checked against the engine's call shape in test_rtc.py; here the processes run end to end.
@pytest.mark.parametrize(
    "inference,inpainting,backend",
    [("sync", "fci", "torch"), ("rtc", "fci", "torch"), ("rtc", "rtc", "torch"), ("sync", "fci", "openvino")],
)
def test_lerobot_rollout_drives_ctvam_on_the_simulated_robot(tmp_path, inference, inpainting, backend):
    checkpoint = write_fetch_checkpoint(tmp_path / "ckpt", task="push")
    results = tmp_path / "results.json"
    run = subprocess.run(
        [
            ROLLOUT, "--robot.type=fetch_sim", f"--robot.image_size={IMAGE}", "--robot.episode_length=8", "--robot.fps=10",
            f"--robot.results_path={results}", f"--robot.calibration_dir={tmp_path / 'calibration'}",
            f"--policy.path={checkpoint}", f"--policy.inpainting={inpainting}", f"--inference.type={inference}",
            f"--policy.inference_backend={backend}",
            "--task=push the block to the red target", "--fps=10", "--duration=3", "--device=cpu",
            "--return_to_initial_position=false", "--play_sounds=false",
        ],
        capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert f"Creating inference engine: {inference}" in run.stderr
    assert "inference error" not in run.stderr, run.stderr[-3000:]
    summary = json.loads(results.read_text())["summary"]
    assert summary["steps"] > summary["held_steps"]  # the policy's commands moved it
    # LeRobot's rollout started each next episode, with its engine reset (LeRobot's SimRobot protocol)
    assert summary["episodes"] >= 2 and "Sim episode ended, starting a new one" in run.stderr
