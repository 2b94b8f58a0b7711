"""Scripted Fetch experts that read privileged sim state (object and goal positions).

Each expert is proportional control on a waypoint, clipped to Fetch's [-1, 1] action box, so the
demonstrations are smooth enough for a policy to imitate. Measure them with::

    python -m lerobot_ctvam.envs.fetch_experts --tasks=reach,push,pick_and_place --seeds=100
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from tqdm import tqdm

from lerobot_ctvam.envs.fetch import FetchEnv, SimState, parse_tasks

GAIN = 10.0  # action per metre of error: full speed (5 cm/step) beyond 10 cm from the waypoint
OPEN, CLOSED = 1.0, -1.0
BLOCK_HALF = 0.025  # half the side of the block (push.xml / pick_and_place.xml)


def _move(grip_pos: np.ndarray, target: np.ndarray, gripper: float, gain: float = GAIN) -> np.ndarray:
    delta = np.clip(gain * (target - grip_pos), -1.0, 1.0)
    return np.append(delta, gripper).astype(np.float32)


class ReachExpert:
    def reset(self) -> None:
        pass

    def __call__(self, s: SimState) -> np.ndarray:
        return _move(s.grip_pos, s.goal, 0.0)


class PushExpert:
    """Go above a point behind the block (on the goal's far side), drop to block height, push through.

    Stateless: if the block slips sideways off the fingers, the same rule lifts and re-approaches.
    """

    behind = BLOCK_HALF + 0.035  # stand-off from the block centre when lining up
    hover = 0.06  # height above the block while moving to the line-up point

    def reset(self) -> None:
        pass

    def __call__(self, s: SimState) -> np.ndarray:
        block, goal, grip = s.object_pos, s.goal, s.grip_pos
        to_goal = goal[:2] - block[:2]
        direction = to_goal / max(np.linalg.norm(to_goal), 1e-6)
        rel = grip[:2] - block[:2]
        along = rel @ direction  # negative when the gripper is behind the block
        lateral = np.linalg.norm(rel - along * direction)
        low = grip[2] < block[2] + 0.02
        if low and along < -0.02 and lateral < 0.015:
            # Lined up: drive the gripper to where it sits when the block centre is on the goal.
            target_xy = goal[:2] - direction * (BLOCK_HALF + 0.015)
            return _move(grip, np.append(target_xy, block[2]), 0.0)
        line_up = np.append(block[:2] - direction * self.behind, block[2])
        if np.linalg.norm(grip[:2] - line_up[:2]) > 0.015:
            # Rise first, then travel above the block, so the fingers never knock it while repositioning.
            if grip[2] < block[2] + 0.7 * self.hover:
                return _move(grip, np.append(grip[:2], block[2] + self.hover), 0.0)
            return _move(grip, line_up + [0.0, 0.0, self.hover], 0.0)
        return _move(grip, line_up, 0.0)


class PickAndPlaceExpert:
    """Open above the block, descend, close, then carry it to the (possibly airborne) goal."""

    grasp_steps = 6  # steps the fingers need to close on the block

    def reset(self) -> None:
        self._closing = 0

    def __call__(self, s: SimState) -> np.ndarray:
        block, goal, grip = s.object_pos, s.goal, s.grip_pos
        holding = np.linalg.norm(block - grip) < 0.02
        if holding and self._closing >= self.grasp_steps:
            return _move(grip, goal, CLOSED)
        if holding:
            self._closing += 1
            return _move(grip, block, CLOSED)
        self._closing = 0
        if np.linalg.norm(grip[:2] - block[:2]) > 0.01:
            return _move(grip, block + [0.0, 0.0, 0.05], OPEN)
        return _move(grip, block, OPEN)


EXPERTS = {"reach": ReachExpert, "push": PushExpert, "pick_and_place": PickAndPlaceExpert}


def make_expert(task: str):
    if task not in EXPERTS:
        raise ValueError(f"No scripted expert for Fetch task {task!r}; experts exist for {sorted(EXPERTS)}.")
    return EXPERTS[task]()


def run_expert_episode(
    env: FetchEnv, seed: int, action_noise: float = 0.0, position_noise: float = 0.0
) -> tuple[list[tuple[dict, np.ndarray, SimState]], bool]:
    """Roll the task's expert out from ``env.reset(seed=seed)``: ``([(observation, action, sim state), ...], success)``.

    action_noise: std of Gaussian noise added to the executed motion (dx, dy, dz), seeded by ``seed``,
    while the returned actions stay the expert's own (DART, Laskey et al. 2017): the demonstrations then
    visit the states just off the expert's path and show how to come back from them, which is where a
    cloned policy drifts to in closed loop.
    position_noise: std (metres) of Gaussian noise on the block's x and y as the expert sees them, drawn
    every step: how precisely a policy must locate the block (a diagnostic; the returned states are true).
    """
    expert = make_expert(env.task)
    expert.reset()
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    steps = []
    while True:
        state = env.sim_state()
        seen = state
        if position_noise > 0 and state.object_pos is not None:
            seen = dataclasses.replace(state, object_pos=state.object_pos + [*rng.normal(0.0, position_noise, 2), 0.0])
        action = expert(seen)
        steps.append((obs, action, state))
        executed = action.copy()
        if action_noise > 0:
            executed[:3] = np.clip(executed[:3] + rng.normal(0.0, action_noise, 3), -1.0, 1.0)
        obs, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            return steps, bool(info["is_success"])


def measure(
    tasks: list[str], seeds: int, image_size: int = 32, action_noise: float = 0.0, position_noise: float = 0.0
) -> dict[str, float]:
    """Expert success rate per task over seeds ``0..seeds-1``."""
    rates = {}
    for task in tasks:
        env = FetchEnv(task, image_size, image_size, image_size, image_size)
        try:
            wins = [
                run_expert_episode(env, seed, action_noise, position_noise)[1]
                for seed in tqdm(range(seeds), desc=task, leave=False)
            ]
        finally:
            env.close()
        rates[task] = float(np.mean(wins))
        print(f"{task}: {sum(wins)}/{seeds} = {100 * rates[task]:.1f}% success")
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="reach,push,pick_and_place", help="comma-separated Fetch tasks")
    parser.add_argument("--seeds", type=int, default=100, help="episodes per task, seeded 0..seeds-1")
    parser.add_argument("--action_noise", type=float, default=0.0, help="std of the executed-motion noise (DART)")
    parser.add_argument("--position_noise", type=float, default=0.0, help="std (m) of the noise on the block position the expert sees")
    args = parser.parse_args()
    measure(parse_tasks(args.tasks), args.seeds, action_noise=args.action_noise, position_noise=args.position_noise)


if __name__ == "__main__":
    main()
