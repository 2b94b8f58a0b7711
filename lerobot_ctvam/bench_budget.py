"""Success on the Fetch suite at an equal training budget: ``ctvam-bench success`` and ``ctvam-bench ablations``.

Every entry is trained by ``lerobot-train`` on the same dataset with the same steps, batch size and
seed, then evaluated by ``lerobot-eval`` on the same fixed seeds. Each run lives in its own directory
under ``--output_dir`` and is reused when its ``eval_info.json`` is already there, so an interrupted
benchmark resumes where it stopped.
"""

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

# No pretrained weights can be downloaded here: every vision encoder starts from random weights.
RANDOM_RESNET = ["--policy.pretrained_backbone_weights=null"]


@dataclass(frozen=True)
class Entry:
    label: str
    policy_args: list[str]


# LeRobot's policies with their own optimiser presets (CT-VAM: the main job's) and random backbones
# (GroupNorm in diffusion's ResNet, as Diffusion Policy trains it from scratch). Diffusion's U-Net has
# Diffusion Policy's original widths (256, 512, 1024): LeRobot's default (512, 1024, 2048) trained at
# 5.1 s/step on two cores, beyond any shared budget. Chunks fit 50-step Fetch episodes: CT-VAM's H=8 for
# ACT (its default 100 would run a whole episode open loop), horizon 16 with 8 executed actions for
# diffusion, which also keeps every frame (its default drops the last 7 of each episode, all of a reach
# episode) and samples with DDIM in 8 steps, as the paper compares.
POLICIES = {
    "ctvam": Entry(
        "CT-VAM (small)",
        ["--policy.type=ctvam", "--policy.preset=small", "--policy.optimizer_lr=3e-4", "--policy.optimizer_lr_backbone=3e-4"],
    ),
    "diffusion": Entry(
        "Diffusion",
        [
            "--policy.type=diffusion", *RANDOM_RESNET, "--policy.use_group_norm=true", "--policy.down_dims=[256,512,1024]",
            "--policy.horizon=16",
            "--policy.n_action_steps=8", "--policy.drop_n_last_frames=0", "--policy.noise_scheduler_type=DDIM",
            "--policy.num_inference_steps=8",
        ],
    ),
    "act": Entry("ACT", ["--policy.type=act", *RANDOM_RESNET, "--policy.chunk_size=8", "--policy.n_action_steps=8"]),
}

_CTVAM = POLICIES["ctvam"].policy_args
# The paper's ablations, each one switch away from the default CT-VAM (TARS, N_q = 32, learnable queries).
ABLATIONS = {
    "tars": Entry("TARS, N_q=32 (default)", _CTVAM),
    "shared_softmax": Entry("shared softmax", [*_CTVAM, "--policy.attention=shared_softmax"]),
    "nq4": Entry("N_q=4", [*_CTVAM, "--policy.num_action_queries=4"]),
    "nq64": Entry("N_q=64", [*_CTVAM, "--policy.num_action_queries=64"]),
    "fixed_queries": Entry("fixed queries", [*_CTVAM, "--policy.learnable_action_queries=false"]),
    "plain": Entry("no TARS (plain flow matching)", [*_CTVAM, "--policy.attention=plain"]),
}


@dataclass(frozen=True)
class Budget:
    dataset_repo_id: str
    dataset_root: Path
    steps: int
    batch_size: int
    tasks: str
    n_episodes: int
    seed: int
    eval_seed: int


def _run(cmd: list[str], log: Path) -> None:
    with log.open("w") as f:
        result = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False)
    if result.returncode:
        raise RuntimeError(f"{cmd[0]} failed (exit {result.returncode}); see {log}")


def train_and_eval(name: str, entry: Entry, budget: Budget, out: Path, bin_dir: Path) -> dict:
    """Train one entry, evaluate it, return its row: label, per-task success %, train minutes."""
    run_dir = out / name
    eval_info = run_dir / "eval" / "eval_info.json"
    timing = run_dir / "train_seconds.txt"
    if not eval_info.exists():
        shutil.rmtree(run_dir, ignore_errors=True)
        run_dir.mkdir(parents=True)
        start = time.perf_counter()
        _run(
            [
                str(bin_dir / "lerobot-train"), *entry.policy_args, "--policy.push_to_hub=false",
                "--policy.device=cpu", f"--dataset.repo_id={budget.dataset_repo_id}",
                f"--dataset.root={budget.dataset_root}", f"--steps={budget.steps}",
                f"--batch_size={budget.batch_size}", f"--seed={budget.seed}", "--num_workers=1",
                "--log_freq=100", f"--save_freq={budget.steps}", f"--output_dir={run_dir / 'train'}",
                "--wandb.enable=false",
            ],
            run_dir / "train.log",
        )
        timing.write_text(f"{time.perf_counter() - start:.0f}\n")
        _run(
            [
                str(bin_dir / "lerobot-eval"), f"--policy.path={run_dir / 'train/checkpoints/last/pretrained_model'}",
                "--env.type=fetch", f"--env.task={budget.tasks}", f"--eval.n_episodes={budget.n_episodes}",
                "--eval.batch_size=1", f"--seed={budget.eval_seed}", f"--output_dir={run_dir / 'eval'}",
            ],
            run_dir / "eval.log",
        )
    groups = json.loads(eval_info.read_text())["per_group"]
    return {
        "label": entry.label,
        "success": {task: groups[task]["pc_success"] for task in budget.tasks.split(",")},
        "train_min": int(timing.read_text()) / 60,
    }


def table(rows: list[dict], budget: Budget) -> str:
    tasks = budget.tasks.split(",")
    lines = [
        (
            f"Same dataset (`{budget.dataset_repo_id}`), {budget.steps} steps at batch {budget.batch_size}, training "
            f"seed {budget.seed}; lerobot-eval on {budget.n_episodes} episodes per task, seeds from "
            f"{budget.eval_seed}. Random initial weights for every vision encoder."
        ),
        "",
        f"| policy | {' | '.join(f'{t} %' for t in tasks)} | mean % | train min |",
        f"|---|{'---|' * len(tasks)}---|---|",
    ]
    for row in rows:
        rates = [row["success"][t] for t in tasks]
        lines.append(
            f"| {row['label']} | {' | '.join(f'{r:.0f}' for r in rates)} | {sum(rates) / len(rates):.1f} "
            f"| {row['train_min']:.1f} |"
        )
    return "\n".join(lines)
