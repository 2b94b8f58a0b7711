"""``--robot.type=fetch_sim``: the Fetch suite as a LeRobot robot (sim-free, so registering it imports no mujoco)."""

from dataclasses import dataclass
from pathlib import Path

from lerobot.robots.config import RobotConfig

from lerobot_ctvam.envs.configuration_fetch import FetchEnvConfig
from lerobot_ctvam.envs.fetch_spec import EPISODE_LENGTH, FPS, check_image_size, parse_tasks


@RobotConfig.register_subclass("fetch_sim")
@dataclass(kw_only=True)
class FetchSimConfig(RobotConfig):
    """A simulated Fetch arm for `lerobot-rollout`, with local or remote inference (see `fetch_sim.FetchSim`).

    task: the Fetch task the sim runs (reach, push, pick_and_place, slide); give the policy the same
        task with `--task`.
    seed: the first episode's start; every later episode takes the next seed.
    image_size: camera frames (square), as the policy's training data had them.
    fps: the sim's control rate (Fetch's own is 25 Hz): it advances one step per period of wall time.
    episode_length: steps before an episode ends unsolved (lerobot-rollout then starts the next one).
    results_path: where `disconnect` writes the episodes' outcomes as JSON (None: log them only).
    real_time: the sim's own stepping and rendering count as robot time, so the arm steps once per period
        of wall time as hardware does (needs a sim step shorter than the period). False: robot time leaves
        them out, so a slow CPU renderer does not cost the policy periods. LeRobot's RTC engine estimates
        its inference delay in wall time; with real_time the actions executed during an inference match
        that estimate (`ctvam-bench delays` uses it).
    """

    task: str = "push"
    seed: int = 0
    image_size: int = 96
    fps: int = FPS
    episode_length: int = EPISODE_LENGTH
    results_path: Path | None = None
    real_time: bool = False

    @property
    def env(self) -> FetchEnvConfig:
        """The suite's env config for this task: LeRobot's rollout takes a simulated robot's env processors
        (identity for Fetch) from it."""
        size = self.image_size
        return FetchEnvConfig(
            task=self.task, episode_length=self.episode_length, observation_height=size, observation_width=size
        )

    def __post_init__(self):
        super().__post_init__()
        if len(parse_tasks(self.task)) != 1:
            raise ValueError(f"fetch_sim runs one task at a time, got task={self.task!r}.")
        check_image_size("fetch_sim image_size", self.image_size, self.image_size)
        if self.fps <= 0 or self.episode_length <= 0:
            raise ValueError(f"fetch_sim needs fps > 0 and episode_length > 0, got {self.fps} and {self.episode_length}.")
