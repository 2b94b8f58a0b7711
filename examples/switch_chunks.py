"""What a join makes of the chunk at each switch, as LeRobot's RTC engine chains them, on recorded episodes.

    python examples/switch_chunks.py CHECKPOINT_DIR --root DATASET_DIR [--task push] [--delays 1 2 3 4]

The engine replans back to back: while a chunk is computed, d actions of the previous one execute, so
every new chunk gets the previous chunk's actions from position d on as its leftover, and the engine then
executes its positions d .. 2d - 1. This script runs that chain open loop on the first steps of recorded
episodes of one task (the observations are the expert's, so every join sees the same frames) and compares
the actions the engine would execute with the expert's at the same steps, in the policy's normalised
action space: their mean speed in the plane (|(x, y)|, where a push moves) and their mean error.
"""

import argparse

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION

from lerobot_ctvam.envs.fetch_spec import TASK_DESCRIPTIONS
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def executed_actions(policy, pre, frames: list[dict], join: str, delay: int, generator) -> tuple[torch.Tensor, torch.Tensor]:
    """The chain over one episode's frames: (executed actions (N, d_a), the expert's at the same steps)."""
    policy.reset()
    executed, expert, chunk = [], [], None
    for t in range(0, len(frames) - 2 * delay, delay):
        batch = pre({**frames[t], "task": [frames[t]["task"]]})
        noise = torch.rand(1, policy.config.chunk_size, policy.action_dim, generator=generator) * 2 - 1
        leftover = None if chunk is None else chunk[0, delay:]
        chunk = policy.predict_action_chunk(
            {k: v for k, v in batch.items() if k != ACTION}, noise=noise, prev_chunk_left_over=leftover,
            inference_delay=None if chunk is None else delay, inpainting=join,
        )  # fmt: skip
        if t:  # the chunk that arrives after this inference: the engine executes its positions d .. 2d - 1
            executed.append(chunk[0, delay : 2 * delay])
            expert.append(torch.stack([pre({**frames[t + delay + i], "task": [frames[t]["task"]]})[ACTION][0] for i in range(delay)]))
    return torch.cat(executed), torch.cat(expert)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--root", required=True, help="a ctvam-record dataset")
    parser.add_argument("--repo_id", default="local/fetch_mt")
    parser.add_argument("--task", default="push")
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--steps", type=int, default=20, help="the first steps of each episode")
    parser.add_argument("--delays", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--joins", nargs="+", default=["none", "fci", "trained"])
    args = parser.parse_args()

    policy = CTVAMPolicy.from_pretrained(args.checkpoint)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    task = TASK_DESCRIPTIONS[args.task]
    episodes = [e for e in range(dataset.meta.total_episodes) if dataset.meta.episodes[e]["tasks"][0] == task][: args.episodes]
    keys = [*policy.config.image_features, "observation.state", ACTION]
    recorded = []
    for e in episodes:
        start = dataset.meta.episodes[e]["dataset_from_index"]
        items = [dataset[start + i] for i in range(args.steps)]
        recorded.append([{**{k: item[k][None] for k in keys}, "task": item["task"]} for item in items])
    joins = [j for j in args.joins if j != "trained" or policy.config.rtc_training_max_delay]
    print(f"{args.checkpoint}: {args.task}, the first {args.steps} steps of {len(episodes)} recorded episodes\n")
    print("| join | d | executed |(x, y)| | expert |(x, y)| | error to the expert |")
    print("|---|---|---|---|---|")
    for delay in args.delays:
        for join in joins:
            generator = torch.Generator().manual_seed(0)
            pairs = [executed_actions(policy, pre, frames, join, delay, generator) for frames in recorded]
            ours, theirs = torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs])
            speed = ours[:, :2].norm(dim=-1).mean().item()
            print(f"| {join} | {delay} | {speed:.3f} | {theirs[:, :2].norm(dim=-1).mean().item():.3f} | "
                  f"{(ours - theirs).abs().mean().item():.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
