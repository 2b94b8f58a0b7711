"""The Fetch MuJoCo suite as LeRobot sees it: two camera views, proprioception, a task sentence.

Wraps gymnasium-robotics' Fetch tasks (v4) in a ``gym.Env`` shaped like LeRobot's own sim envs
(LIBERO, Meta-World): observations are ``{"pixels": {"external", "gripper"}, "agent_pos"}`` so that
``lerobot.envs.utils.preprocess_observation`` turns them into ``observation.images.external``,
``observation.images.gripper`` and ``observation.state``. Object and goal positions stay out of the
observation (the policy has to look); scripted experts read them through :meth:`FetchEnv.sim_state`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lerobot_ctvam.envs.fetch_spec import (  # noqa: F401  (re-exported for the sim's users)
    ACTION_NAMES,
    CAMERAS,
    EPISODE_LENGTH,
    FPS,
    MAX_IMAGE_SIZE,
    POSITION_NAMES,
    STATE_NAMES,
    TASK_DESCRIPTIONS,
    check_image_size,
    parse_tasks,
)
from lerobot_ctvam.extras import require_extra

# The cameras render offscreen; on a headless Linux box only EGL can do that (GLFW needs a display).
# This must run before mujoco is first imported; an explicit MUJOCO_GL always wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

require_extra("fetch", "mujoco", "gymnasium_robotics")

# gymnasium_robotics prints, at import, a notice about its Adroit hands' rewards (not used here) to every
# process's stderr; its notice table lives in farama_notifications, so it is taken out of there first.
from farama_notifications import notifications  # noqa: E402

notifications.pop("gymnasium_robotics", None)

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium_robotics.envs.fetch.pick_and_place import MujocoFetchPickAndPlaceEnv  # noqa: E402
from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv  # noqa: E402
from gymnasium_robotics.envs.fetch.reach import MujocoFetchReachEnv  # noqa: E402
from gymnasium_robotics.envs.fetch.slide import MujocoFetchSlideEnv  # noqa: E402


@dataclass(frozen=True)
class FetchTask:
    env_cls: type
    description: str


ENV_CLASSES = {
    "reach": MujocoFetchReachEnv,
    "push": MujocoFetchPushEnv,
    "pick_and_place": MujocoFetchPickAndPlaceEnv,
    "slide": MujocoFetchSlideEnv,
}
TASKS: dict[str, FetchTask] = {name: FetchTask(ENV_CLASSES[name], TASK_DESCRIPTIONS[name]) for name in TASK_DESCRIPTIONS}

# Solved starts drawn again in a row before reset gives up (each has probability below 0.2).
MAX_START_RESAMPLES = 100
# Camera poses relative to the grip site at reset (metres, world frame), as (eye, look-at) offsets.
# Wrist view: 15 cm behind and 6 cm above the fingertips, looking 6 cm ahead of and 3 cm below them.
WRIST_VIEW = (np.array([-0.15, 0.0, 0.06]), np.array([0.06, 0.0, -0.03]))
# External view: 55 cm to the robot's left and 50 cm above the gripper, looking at the workspace (the
# cube of +-15 cm around the gripper that reach goals and objects are drawn from) with a 42 degree field
# of view (Fetch's camera: 43.3 degrees from 95 cm), so the workspace fills the image: the red target
# covers 1.75x the pixels it did from 80 cm. From the side the arm seldom hides a goal; Fetch's own
# camera faces the robot, and the arm hides goals behind the gripper.
EXTERNAL_VIEW = (np.array([0.0, 0.55, 0.5]), np.array([0.0, 0.0, 0.0]))
EXTERNAL_FOVY = 42.0


# Reach has no block; its frames record one at the centre of the region push and pick_and_place draw
# theirs from (below the gripper's start, resting on the table: gymnasium-robotics' initial grip xy and
# height_offset). In a mixed recording the positions' statistics, which normalise the auxiliary target,
# then describe real blocks: with zeros there the block's std was 57 cm instead of 9, and the perception
# loss too weak (about 36x) to place a block within a centimetre (docs/main_job.md, "What it reached").
NO_BLOCK_POSITION = np.array([1.342, 0.749, 0.425])


@dataclass(frozen=True)
class SimState:
    """Privileged simulator state for scripted experts (never shown to the policy)."""

    grip_pos: np.ndarray  # (3,) gripper site position, metres
    object_pos: np.ndarray | None  # (3,) block/puck centre; None for reach
    goal: np.ndarray  # (3,) target position

    @property
    def positions(self) -> np.ndarray:
        """(6,) float32 [block, goal] as named by POSITION_NAMES (for reach, NO_BLOCK_POSITION)."""
        block = self.object_pos if self.object_pos is not None else NO_BLOCK_POSITION
        return np.concatenate([block, self.goal]).astype(np.float32)


class FetchEnv(gym.Env):
    """One Fetch task with two RGB views and a 10-D proprio state.

    The episode terminates on Fetch's ``is_success`` (like LeRobot's LIBERO and Meta-World envs) and
    is truncated after ``episode_length`` steps. Actions are Fetch's own: ``[dx, dy, dz, gripper]`` in
    [-1, 1], where ``dx..dz`` move the gripper by up to 5 cm per step and ``gripper`` > 0 opens it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(
        self,
        task: str,
        observation_height: int = 96,
        observation_width: int = 96,
        visualization_height: int = 256,
        visualization_width: int = 256,
        episode_length: int = EPISODE_LENGTH,
    ):
        super().__init__()
        tasks = parse_tasks(task)
        if len(tasks) != 1:
            raise ValueError(f"FetchEnv runs one task, got {tasks}; use create_fetch_envs for several.")
        self.task = tasks[0]
        check_image_size("observation", observation_height, observation_width)
        check_image_size("visualization", visualization_height, visualization_width)
        if episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {episode_length}.")
        self.task_description = TASKS[self.task].description
        self.render_mode = "rgb_array"
        self._max_episode_steps = episode_length  # read by lerobot-eval's rollout loop
        self._sizes = (observation_height, observation_width, visualization_height, visualization_width)
        self._sim = None  # built at the first reset: LeRobot's make_env builds envs to take their factories
        self._closed = False
        self._steps = 0
        self._goal_obs: dict[str, np.ndarray] = {}

        image = spaces.Box(0, 255, shape=(observation_height, observation_width, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({view: image for view in CAMERAS}),
                "agent_pos": spaces.Box(-np.inf, np.inf, shape=(len(STATE_NAMES),), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(len(ACTION_NAMES),), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Fetch's reset, except that a start which already satisfies ``is_success`` is drawn again.

        gymnasium-robotics samples the block and the goal independently, so about one push or
        pick_and_place start in seven has the block inside the 5 cm goal region: an episode that
        counts as solved before the policy acts. The rule: after ``reset(seed=seed)``, while the start
        is solved, reset again without a seed, i.e. from the same seeded generator, so a seed still
        names one start. ``info["resampled_starts"]`` says how many starts were drawn again.
        """
        super().reset(seed=seed)
        self._closed = False
        if self._sim is None:
            self._open_sim()
        self._goal_obs, _ = self._sim.reset(seed=seed)
        resampled = 0
        while self._start_is_solved():
            if resampled == MAX_START_RESAMPLES:
                raise RuntimeError(f"{self.task}: {resampled} starts in a row were already solved (seed {seed}).")
            self._goal_obs, _ = self._sim.reset()
            resampled += 1
        # Moves the red target site onto the freshly sampled goal (gymnasium-robotics does this only
        # when its own renderer runs); the goal is fixed for the episode, so once per reset suffices.
        self._sim._render_callback()
        self._steps = 0
        return self._observe(), {"is_success": False, "task": self.task, "resampled_starts": resampled}

    def _open_sim(self) -> None:
        obs_h, obs_w, vis_h, vis_w = self._sizes
        # gymnasium-robotics sizes the offscreen framebuffer from width/height: make it fit both renderers.
        self._sim = TASKS[self.task].env_cls(width=max(obs_w, vis_w), height=max(obs_h, vis_h))
        _mount_cameras(self._sim)
        _show_success_region(self._sim)
        self._camera_renderer = mujoco.Renderer(self._sim.model, obs_h, obs_w)
        self._video_renderer = mujoco.Renderer(self._sim.model, vis_h, vis_w)

    def _start_is_solved(self) -> bool:
        return bool(self._sim._is_success(self._goal_obs["achieved_goal"], self._goal_obs["desired_goal"]))

    def step(self, action: np.ndarray):
        self._require_sim("step")
        try:
            action = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError) as error:
            raise ValueError(f"Fetch actions are 4 numbers [dx, dy, dz, gripper], got {action!r}: {error}") from error
        if action.shape != self.action_space.shape:
            raise ValueError(f"Fetch actions have shape {self.action_space.shape}, got {action.shape}.")
        if not np.isfinite(action).all():  # MuJoCo would integrate a NaN target into a jump of the gripper
            raise ValueError(f"Fetch actions must be finite, got {action.tolist()}.")
        self._goal_obs, reward, _, _, sim_info = self._sim.step(action)
        self._steps += 1
        is_success = bool(sim_info["is_success"])
        truncated = self._steps >= self._max_episode_steps
        info = {"is_success": is_success, "task": self.task}
        return self._observe(), float(reward), is_success, truncated, info

    def render(self) -> np.ndarray:
        """External view at the visualization size, for lerobot-eval's videos."""
        self._require_sim("render")
        return self._render(self._video_renderer, CAMERAS["external"])

    def _require_sim(self, method: str) -> None:
        if self._sim is None:
            when = "after close()" if self._closed else "before reset()"
            raise RuntimeError(f"FetchEnv.{method}() {when}: call reset() to start an episode first.")

    def sim_state(self) -> SimState:
        self._require_sim("sim_state")
        sim_obs = self._goal_obs  # Fetch's goal-env observation; its vector starts with the grip position
        return SimState(
            grip_pos=sim_obs["observation"][:3].copy(),
            object_pos=sim_obs["achieved_goal"].copy() if self._sim.has_object else None,
            goal=sim_obs["desired_goal"].copy(),
        )

    def close(self):
        if self._sim is not None:
            self._camera_renderer.close()
            self._video_renderer.close()
            self._sim.close()
            self._sim = None
        self._closed = True

    def _render(self, renderer: mujoco.Renderer, camera: str) -> np.ndarray:
        renderer.update_scene(self._sim.data, camera=camera)
        return renderer.render().copy()

    def _observe(self) -> dict[str, Any]:
        grip_pos, _, _, fingers, _, _, _, grip_vel, finger_vel = self._sim.generate_mujoco_observations()
        state = np.concatenate([grip_pos, fingers, grip_vel, finger_vel]).astype(np.float32)
        pixels = {view: self._render(self._camera_renderer, camera) for view, camera in CAMERAS.items()}
        return {"pixels": pixels, "agent_pos": state}


def _mount_cameras(sim) -> None:
    """Aim both views at the workspace (see WRIST_VIEW and EXTERNAL_VIEW).

    As shipped, ``gripper_camera_rgb`` sits 3.5 cm below the grip site, so it is inside the table
    whenever the fingers are at block height; it stays on the gripper body (so it moves with the hand),
    and as Fetch holds the gripper's orientation fixed, offsets taken in the world frame stay valid.
    """
    grip = sim.data.site("robot0:grip").xpos
    sim.model.cam_fovy[sim.model.camera(CAMERAS["external"]).id] = EXTERNAL_FOVY
    for view, (eye_offset, look_offset) in (("gripper", WRIST_VIEW), ("external", EXTERNAL_VIEW)):
        _look_at(sim, CAMERAS[view], eye=grip + eye_offset, target=grip + look_offset)


def _look_at(sim, camera_name: str, eye: np.ndarray, target: np.ndarray) -> None:
    """Place a camera (in its own body's frame) at world point ``eye``, looking at ``target``, image up = +z."""
    camera = sim.model.camera(camera_name).id
    body = sim.model.cam_bodyid[camera]
    forward = (target - eye) / np.linalg.norm(target - eye)
    # MuJoCo cameras look along their -z axis with +y up in the image.
    up = np.array([0.0, 0.0, 1.0]) - forward[2] * forward
    up /= np.linalg.norm(up)
    world_rot = np.stack([np.cross(up, -forward), up, -forward], axis=1)
    body_rot = sim.data.xmat[body].reshape(3, 3)
    sim.model.cam_pos[camera] = body_rot.T @ (eye - sim.data.xpos[body])
    mujoco.mju_mat2Quat(sim.model.cam_quat[camera], (body_rot.T @ world_rot).flatten())


def _show_success_region(sim) -> None:
    """Draw the red target as the region that counts as success: a translucent sphere whose radius is
    the task's distance threshold (5 cm), instead of Fetch's 2 cm marker (2-3 px in a 96 px view)."""
    target = sim.model.site("target0").id
    sim.model.site_size[target] = sim.distance_threshold
    sim.model.site_rgba[target] = [1.0, 0.0, 0.0, 0.5]


def create_fetch_envs(
    task: str,
    n_envs: int,
    use_async_envs: bool = False,
    **env_kwargs,
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """``{task: {0: VectorEnv of n_envs FetchEnv}}``, one suite per task so lerobot-eval reports each."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be at least 1, got {n_envs}.")
    envs = {}
    for name in parse_tasks(task):
        fns: list[Callable[[], FetchEnv]] = [lambda name=name: FetchEnv(name, **env_kwargs)] * n_envs
        if use_async_envs and n_envs > 1:
            # forkserver: each worker opens its own EGL context instead of inheriting the parent's.
            envs[name] = {0: gym.vector.AsyncVectorEnv(fns, context="forkserver")}
        else:
            envs[name] = {0: gym.vector.SyncVectorEnv(fns)}
    return envs
