"""Success on the Fetch suite at an equal training budget: ``ctvam-bench success`` and ``ctvam-bench ablations``.

Every entry is trained by ``lerobot-train`` on the same dataset with the same batch size and seed, for
the same steps or (``--minutes``) the same wall-clock minutes, then evaluated by ``lerobot-eval`` on the
same fixed seeds. Each run lives in its own directory under ``--output_dir`` and is reused when its
``eval_info.json`` is already there, so an interrupted benchmark resumes where it stopped.
"""

import json
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_ctvam.stats import percent_interval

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
# episode) and samples with DDIM in 8 steps, as the paper compares. No entry augments its images (CT-VAM's
# recipe has no random shift; diffusion's random crop is off by default).
POLICIES = {
    # The main job's recipe (docs/main_job.md): the small preset (conv stem, no random shift, lr 1e-3) and the
    # sim-only block and goal positions as a training target.
    "ctvam": Entry("CT-VAM (small)", ["--policy.type=ctvam", "--policy.preset=small", f"--policy.aux_target_key={OBS_ENV_STATE}"]),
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
    # Equal wall-clock training minutes instead of equal steps: each entry's steps come from a timed probe.
    minutes: float | None = None

    def __post_init__(self):
        if self.minutes is not None and self.minutes <= 0:
            raise ValueError(f"--minutes must be positive, got {self.minutes}.")


# A probe of this many steps times the last log interval: start-up and the loader's first batches fall before it.
PROBE_STEPS, PROBE_LOG_FREQ = 40, 20


def run_logged(cmd: list[str], log: Path) -> None:
    with log.open("w") as f:
        result = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False)
    if result.returncode:
        raise RuntimeError(f"{cmd[0]} failed (exit {result.returncode}); see {log}")


def _train_cmd(entry: Entry, budget: Budget, dataset_root: Path, steps: int, output_dir: Path, bin_dir: Path,
               log_freq: int = 100, save: bool = True) -> list[str]:
    return [
        str(bin_dir / "lerobot-train"), *entry.policy_args, "--policy.push_to_hub=false",
        "--policy.device=cpu", f"--dataset.repo_id={budget.dataset_repo_id}",
        f"--dataset.root={dataset_root}", f"--steps={steps}",
        f"--batch_size={budget.batch_size}", f"--seed={budget.seed}", "--num_workers=1",
        f"--log_freq={log_freq}", f"--save_freq={steps}", f"--save_checkpoint={str(save).lower()}",
        f"--output_dir={output_dir}", "--trackio.enable=false",
    ]


def step_seconds(train_log: str) -> float:
    """Seconds per training step in lerobot-train's last logged interval (update plus waiting for data)."""
    logged = re.findall(r"updt_s:([0-9.]+) data_s:([0-9.]+)", train_log)
    if not logged:
        raise RuntimeError("lerobot-train logged no step times (updt_s/data_s)")
    update, data = logged[-1]
    return float(update) + float(data)


def plan_steps(name: str, entry: Entry, budget: Budget, out: Path, bin_dir: Path) -> int:
    """The entry's training steps: the budget's, or as many as its probe says fit the budget's minutes.
    Kept in ``<run>/steps.txt``, so a rerun trains the same steps; the benchmark probes every entry before
    training any, so all probes see the same machine."""
    if budget.minutes is None:
        return budget.steps
    run_dir = out / name
    steps_file = run_dir / "steps.txt"
    if not steps_file.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / "probe"
        dataset_root = training_dataset(entry, budget, out, bin_dir)
        run_logged(_train_cmd(entry, budget, dataset_root, PROBE_STEPS, probe, bin_dir, PROBE_LOG_FREQ, save=False), run_dir / "probe.log")
        shutil.rmtree(probe, ignore_errors=True)  # lerobot-train writes nothing there without checkpoints
        steps_file.write_text(f"{max(1, int(budget.minutes * 60 / step_seconds((run_dir / 'probe.log').read_text())))}\n")
    return int(steps_file.read_text())


def training_dataset(entry: Entry, budget: Budget, out: Path, bin_dir: Path) -> Path:
    """The dataset an entry trains on. A policy that does not take the sim-only positions as a training
    target (CT-VAM's aux_target_key) would take them as an input the env never gives: it gets a copy
    without them, made by lerobot-edit-dataset."""
    meta = LeRobotDatasetMetadata(budget.dataset_repo_id, root=budget.dataset_root)
    if OBS_ENV_STATE not in meta.features or any(a.startswith("--policy.aux_target_key=") for a in entry.policy_args):
        return budget.dataset_root
    copy = out / "dataset_without_positions"
    if not (copy / "meta" / "info.json").exists():
        shutil.rmtree(copy, ignore_errors=True)
        out.mkdir(parents=True, exist_ok=True)
        run_logged(
            [
                str(bin_dir / "lerobot-edit-dataset"), f"--repo_id={budget.dataset_repo_id}",
                f"--root={budget.dataset_root}", f"--new_repo_id={budget.dataset_repo_id}", f"--new_root={copy}",
                "--operation.type=remove_feature", f"--operation.feature_names=['{OBS_ENV_STATE}']",
            ],
            out / "dataset_without_positions.log",
        )
    return copy


def train_and_eval(name: str, entry: Entry, budget: Budget, steps: int, out: Path, bin_dir: Path) -> dict:
    """Train one entry for ``steps``, evaluate it, return its row: label, per-task success %, steps, train minutes."""
    run_dir = out / name
    eval_info = run_dir / "eval" / "eval_info.json"
    timing = run_dir / "train_seconds.txt"
    if not eval_info.exists():
        for stale in ("train", "eval"):
            shutil.rmtree(run_dir / stale, ignore_errors=True)
        run_dir.mkdir(parents=True, exist_ok=True)
        dataset_root = training_dataset(entry, budget, out, bin_dir)
        start = time.perf_counter()
        run_logged(_train_cmd(entry, budget, dataset_root, steps, run_dir / "train", bin_dir), run_dir / "train.log")
        timing.write_text(f"{time.perf_counter() - start:.0f}\n")
        run_logged(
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
        "steps": steps,
        "train_min": int(timing.read_text()) / 60,
    }


def _rate_with_interval(percent: float, n: int) -> str:
    low, high = percent_interval(percent, n)
    return f"{percent:.0f} [{low:.0f}, {high:.0f}]"


def table(rows: list[dict], budget: Budget) -> str:
    tasks = budget.tasks.split(",")
    length = f"{budget.minutes:g} training minutes" if budget.minutes is not None else f"{budget.steps} steps"
    lines = [
        (
            f"Same dataset (`{budget.dataset_repo_id}`), {length} at batch {budget.batch_size}, training "
            f"seed {budget.seed}; lerobot-eval on {budget.n_episodes} episodes per task, seeds from "
            f"{budget.eval_seed}; success % [Wilson 95% interval]. Random initial weights for every vision encoder."
        ),
        "",
        f"| policy | {' | '.join(f'{t} %' for t in tasks)} | mean % | steps | train min |",
        f"|---|{'---|' * len(tasks)}---|---|---|",
    ]
    for row in rows:
        rates = [row["success"][t] for t in tasks]
        cells = " | ".join(_rate_with_interval(r, budget.n_episodes) for r in rates)
        lines.append(f"| {row['label']} | {cells} | {sum(rates) / len(rates):.1f} | {row['steps']} | {row['train_min']:.1f} |")
    return "\n".join(lines)
