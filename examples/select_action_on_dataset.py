"""Load a CT-VAM checkpoint with its processors and act on frames of a LeRobot dataset.

    python examples/select_action_on_dataset.py CHECKPOINT_DIR_OR_REPO_ID REPO_ID [--root DATASET_DIR]
"""

import argparse

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("repo_id")
    parser.add_argument("--root", default=None)
    parser.add_argument("--frames", type=int, default=4)
    args = parser.parse_args()

    policy = CTVAMPolicy.from_pretrained(args.checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    indices = torch.linspace(0, len(dataset) - 1, args.frames).long().tolist()
    items = [dataset[i] for i in indices]
    keys = [*policy.config.image_features, "observation.state"]
    batch = {k: torch.stack([item[k] for item in items]) for k in keys}
    batch["task"] = [item["task"] for item in items]

    policy.reset()
    actions = post(policy.select_action(pre(batch)))
    print(f"frames {indices} of {args.repo_id}; tasks {batch['task']}")
    print(f"actions {tuple(actions.shape)} (dataset action shape {tuple(dataset.meta.features['action']['shape'])}), "
          f"finite: {bool(torch.isfinite(actions).all())}")
    print(actions)


if __name__ == "__main__":
    main()
