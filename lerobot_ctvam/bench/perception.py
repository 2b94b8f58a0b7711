"""How well a checkpoint's perception head finds what its auxiliary target names, on a dataset's frames.

    ctvam-bench perception --policy.path=OUT/train/checkpoints/last/pretrained_model --dataset.root=DIR

For every task of the dataset (record held-out episodes for it: ``ctvam-record --positions=true`` on
seeds no training used), the RMS error of the head's estimate per target dimension, in the dataset's
units (metres for ctvam-record's block and goal positions), on all frames and on each episode's first
frame, beside the target's own spread (the error a constant guess at its mean would make). The flow
loss says nothing about this; a push needs the block within about a centimetre (docs/main_job.md).
"""

import numpy as np
import torch
from lerobot.configs.types import NormalizationMode
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import NormalizerProcessorStep
from tqdm import tqdm

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def perception_errors(policy_path: str, repo_id: str, root: str, batch_size: int = 32) -> dict[str, dict]:
    """Per task: target names, RMS error on all frames and on first frames, the target's std (dataset units)."""
    policy = CTVAMPolicy.from_pretrained(policy_path).eval()
    config = policy.config
    key = config.aux_target_key
    if not key:
        raise ValueError(f"{policy_path} was trained without --policy.aux_target_key: it has no perception head.")
    if config.normalization_mapping["ENV"] is not NormalizationMode.MEAN_STD:
        raise ValueError(f"The perception check reads mean/std-normalised targets; {policy_path} uses "
                         f"{config.normalization_mapping['ENV']} for '{key}'.")
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    if key not in meta.features:
        raise ValueError(f"The dataset at {root} has no '{key}'; record it with ctvam-record --positions=true.")
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=policy_path)
    normalizer = next(step for step in preprocessor.steps if isinstance(step, NormalizerProcessorStep))
    scale = np.asarray(normalizer.stats[key]["std"], dtype=np.float64) + normalizer.eps
    # Frames stored as images decode no video: naming PyAV skips LeRobot's torchcodec probe and its page
    # of warnings on machines where torchcodec's FFmpeg libraries are missing (as the recorder does).
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(config, meta),
                             video_backend=None if meta.video_keys else "pyav")
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False)
    errors, targets, tasks, first = [], [], [], []
    with torch.no_grad():
        for raw in tqdm(loader, desc="perception", unit="batch"):
            perceived, target = policy.perceive(preprocessor(raw))
            errors.append((perceived - target).double().numpy() * scale)
            targets.append(target.double().numpy() * scale)  # its spread in dataset units (the mean drops out)
            tasks += raw["task"]
            first.append((raw["frame_index"] == 0).numpy())
    errors, targets, first = np.concatenate(errors), np.concatenate(targets), np.concatenate(first)
    tasks = np.array(tasks)
    names = meta.features[key]["names"] or [str(i) for i in range(errors.shape[1])]
    return {
        task: {
            "names": list(names),
            "rms": np.sqrt((errors[tasks == task] ** 2).mean(0)).tolist(),
            "rms_first": np.sqrt((errors[(tasks == task) & first] ** 2).mean(0)).tolist(),
            "std": targets[tasks == task].std(0).tolist(),
            "frames": int((tasks == task).sum()),
        }
        for task in sorted(set(tasks))
    }


def table(results: dict[str, dict], unit_scale: float = 100.0, unit: str = "cm") -> str:
    """Markdown: one row per task and target dimension."""
    lines = [f"| task | target | RMS error, all frames ({unit}) | RMS error, first frames ({unit}) | target std ({unit}) | frames |",
             "|---|---|---|---|---|---|"]
    for task, r in results.items():
        for i, name in enumerate(r["names"]):
            lines.append(f"| {task} | {name} | {r['rms'][i] * unit_scale:.2f} | {r['rms_first'][i] * unit_scale:.2f} | "
                         f"{r['std'][i] * unit_scale:.2f} | {r['frames']} |")
    return "\n".join(lines)
