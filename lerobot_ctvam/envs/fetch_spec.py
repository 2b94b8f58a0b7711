"""What the Fetch suite is, without the simulator: tasks, rates, cameras, feature names, size checks.

Kept apart from ``fetch.py`` so that registering ``--env.type=fetch`` (LeRobot imports every installed
plugin in every process) imports neither mujoco nor gymnasium-robotics.
"""

from __future__ import annotations

from collections.abc import Sequence

TASK_DESCRIPTIONS = {
    "reach": "reach the red target",
    "push": "push the block to the red target",
    "pick_and_place": "pick up the block and place it at the red target",
    "slide": "slide the puck to the red target",
}

FPS = 25  # Fetch's control rate: 20 substeps of 2 ms per step.
EPISODE_LENGTH = 50  # Fetch's default max_episode_steps.
# Camera names in gymnasium-robotics' Fetch XML (robot.xml), keyed by our view names.
CAMERAS = {"external": "external_camera_0", "gripper": "gripper_camera_rgb"}
# The offscreen framebuffer is sized to the largest requested image; software EGL here fails to
# allocate one between 8192 and 16384 px, so we refuse anything above this well-tested bound.
MAX_IMAGE_SIZE = 2048
STATE_NAMES = [
    "grip_x", "grip_y", "grip_z",
    "finger_r", "finger_l",
    "grip_vx", "grip_vy", "grip_vz",
    "finger_r_vel", "finger_l_vel",
]  # fmt: skip
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]
# SimState.positions: block centre and goal (metres, world frame); reach's block is fetch.NO_BLOCK_POSITION.
POSITION_NAMES = ["block_x", "block_y", "block_z", "goal_x", "goal_y", "goal_z"]


def parse_tasks(task: str | Sequence[str]) -> list[str]:
    """``"reach,push"`` -> ``["reach", "push"]``, rejecting names that are not Fetch tasks."""
    names = [t.strip() for t in task.split(",")] if isinstance(task, str) else [t.strip() for t in task]
    names = [t for t in names if t]
    if not names:
        raise ValueError(f"No Fetch task given; choose from {sorted(TASK_DESCRIPTIONS)}.")
    unknown = [t for t in names if t not in TASK_DESCRIPTIONS]
    if unknown:
        raise ValueError(f"Unknown Fetch task(s) {unknown}; choose from {sorted(TASK_DESCRIPTIONS)}.")
    return names


def check_image_size(name: str, height: int, width: int) -> None:
    for side, value in (("height", height), ("width", width)):
        if not isinstance(value, int) or not 0 < value <= MAX_IMAGE_SIZE:
            raise ValueError(
                f"{name} {side}={value!r} cannot be rendered by the Fetch cameras: "
                f"it must be an integer in [1, {MAX_IMAGE_SIZE}] (the offscreen framebuffer limit)."
            )
