"""FetchSim: the Fetch suite as a LeRobot `Robot`, for `lerobot-rollout` (sync, RTC or remote inference).

It keeps time like a real arm: from the first command on, the sim advances one control step per period
of wall time whether or not an action came. A period without an action holds the arm (no motion, the last gripper command), so an
inference that stalls costs the episode time, as it would on hardware.

Episodes follow LeRobot's protocol for simulated robots (`lerobot.robots.SimRobot`): when one ends, the arm
ignores commands until `lerobot-rollout` starts the next (`start_episode`, from the next seed; solved starts
drawn again, as in the suite) and resets its inference engine, so that every episode starts from a fresh
plan, as on a robot whose scene is set up again between episodes. The robot clock restarts with the
episode's first command. Outcomes are logged, and written as JSON at disconnect when `results_path` is set.
"""

import json
import logging
import time
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.robots.sim_robot import SimRobot
from lerobot.sim.types import EnvDescriptor
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected
from lerobot.utils.feature_spec import FeatureSpec

from lerobot_ctvam.envs.config_fetch_sim import FetchSimConfig
from lerobot_ctvam.envs.fetch import FetchEnv
from lerobot_ctvam.envs.fetch_spec import CAMERAS

logger = logging.getLogger(__name__)

# LeRobot's runtime takes a robot's scalar features only when they end in .pos or .vel
# (lerobot/rollout/context.py). Same order as the suite's state and action vectors.
ROBOT_STATE_NAMES = [
    "grip_x.pos", "grip_y.pos", "grip_z.pos",
    "finger_r.pos", "finger_l.pos",
    "grip_x.vel", "grip_y.vel", "grip_z.vel",
    "finger_r.vel", "finger_l.vel",
]  # fmt: skip
ROBOT_ACTION_NAMES = ["x.vel", "y.vel", "z.vel", "gripper.pos"]  # the suite's dx, dy, dz (5 cm/step at 1), gripper (> 0 opens)

# What lerobot-policy-server must declare to serve fetch_sim (its --semantics, --features, --action_feature).
SEMANTICS = "fetch_sim-delta-v1"
ACTION_FEATURE = FeatureSpec("action", (len(ROBOT_ACTION_NAMES),), "float32", names=ROBOT_ACTION_NAMES, semantics=SEMANTICS)


def observation_features(image_size: int, state_dim: int = len(ROBOT_STATE_NAMES)) -> list[FeatureSpec]:
    """fetch_sim's observation as the server declares it: the state with its names, then the cameras."""
    state = FeatureSpec("observation.state", (state_dim,), "float32", names=ROBOT_STATE_NAMES[:state_dim], semantics=SEMANTICS)
    cameras = [FeatureSpec(f"observation.images.{v}", (image_size, image_size, 3), "uint8", "rgb", semantics=SEMANTICS) for v in CAMERAS]
    return [state, *cameras]


# A period counts as missed (the arm holds) once 1.5 periods have passed since the last step: the
# control loop's own jitter never inserts a hold step.
MISSED_PERIOD = 1.5


class FetchSim(SimRobot):
    """A SimRobot for LeRobot's episode protocol (`episode_ended`, `start_episode`), with its own scene."""

    config_class = FetchSimConfig
    name = "fetch_sim"
    # LeRobot's remote and RTC engines hold the robot while they wait for actions (see `hold`).
    supports_command_hold = True

    def __init__(self, config: FetchSimConfig):
        Robot.__init__(self, config)  # not SimRobot's, which makes a LeRobot env: the scene is built at connect
        self.config = config
        # What LeRobot's rollout checks a checkpoint and a policy server's declarations against.
        self.descriptor = EnvDescriptor(
            sim_type="fetch_sim", semantics=SEMANTICS, features=tuple(observation_features(config.image_size)),
            action_feature=ACTION_FEATURE, control_mode="delta", fps=config.fps, tasks={config.task: [0]},
            max_episode_steps=config.episode_length, robot_type=self.name,
        )  # fmt: skip
        self.period_s = 1.0 / config.fps
        self.episodes: list[dict[str, Any]] = []
        self._env: FetchEnv | None = None

    @property
    def observation_features(self) -> dict:
        size = self.config.image_size
        return {**dict.fromkeys(ROBOT_STATE_NAMES, float), **{view: (size, size, 3) for view in CAMERAS}}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ROBOT_ACTION_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self._env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        size = self.config.image_size
        self._env = FetchEnv(self.config.task, size, size, size, size, self.config.episode_length)
        self._start_episode(self.config.seed)
        logger.info("fetch_sim connected: %s, %d Hz, first seed %d", self.config.task, self.config.fps, self.config.seed)

    @check_if_not_connected
    def get_observation(self) -> dict[str, Any]:
        self._hold_missed_periods()
        obs = self._observation
        return {**dict(zip(ROBOT_STATE_NAMES, obs["agent_pos"].tolist(), strict=True)), **obs["pixels"]}

    @check_if_not_connected
    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        missing = [name for name in ROBOT_ACTION_NAMES if name not in action]
        if missing:
            hint = (
                " (LeRobot's return to the initial position sends joint positions: fetch_sim moves by velocity "
                "commands, so run lerobot-rollout with --return_to_initial_position=false)"
                if set(action) <= set(ROBOT_STATE_NAMES) else ""
            )
            raise KeyError(f"fetch_sim action is missing {missing}; it has {sorted(action)}{hint}.")
        values = []
        for name in ROBOT_ACTION_NAMES:
            try:
                values.append(float(action[name]))
            except (TypeError, ValueError) as error:
                raise ValueError(f"fetch_sim action '{name}' must be a number, got {action[name]!r}.") from error
        # Checked before clipping: np.clip turns +-inf into +-1, a full-speed command nobody sent.
        if not np.isfinite(values).all():
            raise ValueError(f"fetch_sim got a non-finite action {action}.")
        command = np.clip(np.array(values, dtype=np.float32), -1.0, 1.0)
        if self._episode is None:
            return dict(zip(ROBOT_ACTION_NAMES, command.tolist(), strict=True))  # ignored: the episode has ended
        if self._last_step_s is None:
            self._last_step_s = time.perf_counter() - self.period_s
        self._hold_missed_periods()
        early_s = self._last_step_s + self.period_s - time.perf_counter()
        if early_s > 0:  # a command comes at most once per period, as a real controller takes it
            time.sleep(early_s)
        self._step(command, held=False)
        return dict(zip(ROBOT_ACTION_NAMES, command.tolist(), strict=True))

    def hold(self) -> None:
        """Nothing to send: a period without a command already holds the arm (a held step)."""

    @property
    def episode_ended(self) -> bool:
        return self.is_connected and self._episode is None

    def start_episode(self, seed: int | None = None) -> None:
        """The next episode (LeRobot's rollout calls this once `episode_ended`): from `seed`, by default the
        seed after the last episode's."""
        if seed is None:
            seed = self.episodes[-1]["seed"] + 1 if self.episodes else self.config.seed
        self._start_episode(seed)

    @check_if_not_connected
    def disconnect(self) -> None:
        self._env.close()
        self._env = None
        summary = self.summary()
        logger.info(
            "fetch_sim: %d/%d episodes solved (%s); %d held steps of %d",
            summary["successes"], summary["episodes"], self.config.task, summary["held_steps"], summary["steps"],
        )
        if self.config.results_path is not None:
            self.config.results_path.parent.mkdir(parents=True, exist_ok=True)
            self.config.results_path.write_text(json.dumps({"summary": summary, "episodes": self.episodes}, indent=2))

    def summary(self) -> dict[str, Any]:
        """Outcomes of the finished episodes, and how the actions arrived (an episode in progress is left out)."""
        done = self.episodes
        jumps = [j for e in done for j in e["action_jumps"]]
        steps = sum(e["steps"] for e in done)
        return {
            "task": self.config.task,
            "episodes": len(done),
            "successes": sum(e["success"] for e in done),
            "success_rate": sum(e["success"] for e in done) / len(done) if done else None,
            "steps": steps,
            "held_steps": sum(e["held_steps"] for e in done),
            "action_jump_mean": float(np.mean(jumps)) if jumps else None,
            "action_jump_max": float(np.max(jumps)) if jumps else None,
            "commands_hz": self.config.fps * (steps - sum(e["held_steps"] for e in done)) / steps if steps else None,
        }

    def _start_episode(self, seed: int) -> None:
        self._observation, info = self._env.reset(seed=seed)
        self._last_step_s: float | None = None  # the robot clock starts with the episode's first command
        self._episode: dict[str, Any] | None = {
            "seed": seed, "success": False, "steps": 0, "held_steps": 0, "action_jumps": [],
            "resampled_starts": info["resampled_starts"],
        }  # fmt: skip
        self._gripper = 0.0
        self._last_command: np.ndarray | None = None

    def _hold_missed_periods(self) -> None:
        if self._episode is None or self._last_step_s is None:  # the clock starts with the first command
            return
        # Counted once, so a sim step slower than a period cannot keep this catching up forever.
        missed = int((time.perf_counter() - self._last_step_s) / self.period_s - (MISSED_PERIOD - 1))
        for _ in range(missed):
            self._step(np.array([0.0, 0.0, 0.0, self._gripper], dtype=np.float32), held=True)
            if self._episode is None:  # it ran out holding
                break

    def _step(self, command: np.ndarray, held: bool) -> None:
        episode = self._episode
        if not held:
            if self._last_command is not None:
                episode["action_jumps"].append(float(np.abs(command - self._last_command).max()))
            self._last_command, self._gripper = command, float(command[3])
        started = time.perf_counter()
        self._observation, _, terminated, truncated, info = self._env.step(command)
        # Robot time leaves out the sim's own stepping and rendering (tens of ms on a CPU renderer), unless
        # real_time: then the period runs from the step's start, as on hardware.
        done = time.perf_counter()
        sim_s = 0.0 if self.config.real_time else done - started
        self._last_step_s = self._last_step_s + self.period_s + sim_s if held else started + sim_s
        episode["steps"] += 1
        episode["held_steps"] += held
        if terminated or truncated:
            episode["success"] = bool(info["is_success"])
            self.episodes.append(episode)
            logger.info(
                "fetch_sim episode %d (seed %d): %s in %d steps",
                len(self.episodes), episode["seed"], "solved" if episode["success"] else "not solved", episode["steps"],
            )
            self._episode = None  # commands are ignored until start_episode
