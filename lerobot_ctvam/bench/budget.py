"""Success on the Fetch suite at an equal training budget: ``ctvam-bench success``, ``ablations`` and ``recipes``.

Every entry is trained by ``lerobot-train`` on the same dataset with the same batch size, for the same
steps or (``--minutes``) the same wall-clock minutes, once per training seed (one draw each: two draws of
one recipe differ by up to 28 points), then every draw is evaluated by ``lerobot-eval`` on the same fixed
seed sets: validation seeds, on which recipes are chosen, and test seeds, on which no choice is made and
which the headline figures report. Each draw lives in its own directory under ``--output_dir``
(``<entry>/seed_<seed>/``) and is reused when its training time and its ``eval_info.json`` files are
there, so an interrupted benchmark resumes where it stopped.
"""

import json
import os
import re
import shutil
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from statistics import mean

from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_ctvam.stats import percent_interval

# No pretrained weights can be downloaded here: every vision encoder starts from random weights.
RANDOM_RESNET = ["--policy.pretrained_backbone_weights=null"]


@dataclass(frozen=True)
class Entry:
    label: str
    train_args: list[str]

    @property
    def is_ctvam(self) -> bool:
        return "--policy.type=ctvam" in self.train_args


# Pixels alone: the small preset (conv stem, no random shift, lr 1e-3) on the cameras, the state and the task,
# what any LeRobot dataset has. Each other recipe is one change against it, kept as a row whether or not it
# helped; the main job's (examples/main_job.sh) is plan40.
_PIXELS = ["--policy.type=ctvam", "--policy.preset=small"]
_CHUNK24 = [*_PIXELS, "--policy.chunk_size=24", "--policy.plan_target_horizon=48"]
_MASKED = "--policy.do_mask_loss_for_padding=true"
_MAIN_JOB = [*_PIXELS, "--policy.plan_target_horizon=40"]
RECIPES = {
    "pixels": Entry("CT-VAM (small), pixels alone", _PIXELS),
    # The sim-only block and goal positions as a training target (a real robot's dataset has none).
    "aux": Entry("CT-VAM (small) + sim positions as a training target", [*_PIXELS, f"--policy.aux_target_key={OBS_ENV_STATE}"]),
    # DrQ's augmentation: with the positions as a target it cost push precision (the block moves in the image
    # while its target stays); from pixels alone the gripper and the block move together.
    "shift4": Entry("CT-VAM (small), pixels alone, 4 px random shift", [*_PIXELS, "--policy.image_random_shift=4"]),
    # Explicit image coordinates: 16 spatial soft-argmax keypoints per view and tapped layer as dense tokens.
    "keypoints16": Entry("CT-VAM (small), pixels alone, 16 keypoints", [*_PIXELS, "--policy.num_keypoints=16"]),
    # pi0's flow-time distribution: more training samples near pure noise, where the chunk can come from the
    # observation alone, so more of the loss's gradient reaches the encoder.
    "noisy_tau": Entry("CT-VAM (small), pixels alone, flow time Beta(1, 1.5)", [*_PIXELS, "--policy.flow_time_beta=[1.0,1.5]"]),
    # LeRobot's EMA of the weights with Diffusion Policy's warm-up schedule (lerobot-train --ema.type), evaluated
    # with the averaged weights.
    "ema": Entry("CT-VAM (small), pixels alone, EMA weights", [*_PIXELS, "--ema.type=warmup"]),
    # The paper's sampling, from the noise itself, where the small preset now starts at its mean (the same
    # training: the scale acts at inference only).
    "noise1": Entry("CT-VAM (small), pixels alone, sampled from U[-1, 1]", [*_PIXELS, "--policy.inference_noise_scale=1.0"]),
    # A target from the demonstrations' own actions in place of the sim's positions: the mean action of each
    # window of 8 over the 32 steps after the chunk (where the arm goes next: to the block, then the goal).
    "plan40": Entry("CT-VAM (small), pixels alone, plan target to 40 steps", _MAIN_JOB),
    # A chunk of 16 of which 8 run (n_action_steps stays 8): each chunk says where the motion goes beyond what
    # runs, and the engines' joins keep 8 or more actions at delays of 6 and 8, where a chunk of 8 runs dry.
    "chunk16": Entry("CT-VAM (small), pixels alone, chunk 16, 8 executed", [*_PIXELS, "--policy.chunk_size=16"]),
    # Longer chunks (8 executed) with the plan target beyond them, to 48 steps, for the engines' joins at
    # delays of up to 8 (a chunk of 16) or 11 actions (24), as a slow model has: inferring back to back at a
    # delay of d leaves each chunk H - d fresh actions to cover the next d.
    "chunk16plan48": Entry(
        "CT-VAM (small), pixels alone, chunk 16, 8 executed, plan target to 48 steps",
        [*_PIXELS, "--policy.chunk_size=16", "--policy.plan_target_horizon=48"],
    ),
    "chunk24plan48": Entry(
        "CT-VAM (small), pixels alone, chunk 24, 8 executed, plan target to 48 steps",
        _CHUNK24,
    ),
    # Most Fetch episodes end within 14 frames, so most of a chunk of 24 lies past the episode's end: LeRobot
    # pads it with copies of the last action, which take most of the loss unless they are left out of it.
    "chunk24plan48masked": Entry(
        "CT-VAM (small), pixels alone, chunk 24, 8 executed, plan target to 48 steps, padding out of the loss",
        [*_CHUNK24, _MASKED],
    ),
    # The plan target's windows of 8 from step 8 on, inside the chunk of 24 (its windows of 24 from step 24 on
    # lie past the end of most episodes: one window, mostly empty).
    "chunk24plan48w8": Entry(
        "CT-VAM (small), pixels alone, chunk 24, 8 executed, plan target to 48 steps in windows of 8, padding out of the loss",
        [*_CHUNK24, _MASKED, "--policy.plan_target_window=8"],
    ),
    # Training-time RTC on the chunk of 24 for a slow model (d = 11 at 25 Hz): the model learns to continue the
    # d ~ U{0..11} actions that execute while it runs, in place of planning from a frame d steps old alone.
    "chunk24plan48w8prefix11": Entry(
        "CT-VAM (small), pixels alone, chunk 24, 8 executed, plan target to 48 steps in windows of 8, padding out "
        "of the loss, prefix conditioning to 11 actions",
        [*_CHUNK24, _MASKED, "--policy.plan_target_window=8", "--policy.rtc_training_max_delay=11"],
    ),
    # Training-time RTC on the main job's recipe: the first d ~ U{0..4} actions enter clean and out of the loss,
    # so that the engines' `trained` join can hand the executed prefix to the model.
    "plan40prefix4": Entry(
        "CT-VAM (small), pixels alone, plan target to 40 steps, prefix conditioning to 4 actions",
        [*_PIXELS, "--policy.plan_target_horizon=40", "--policy.rtc_training_max_delay=4"],
    ),
}

# LeRobot's policies with their own optimiser presets and random backbones (GroupNorm in diffusion's ResNet,
# as Diffusion Policy trains it from scratch), configured for this machine: each step should cost about what
# CT-VAM's does. ResNet18, the smallest backbone both take, is the floor: on 96x96 frames at one torch thread
# (2026-12-24, Zen 5) CT-VAM steps in 0.20 s, ACT's defaults in 1.75 s and diffusion's (U-Net 256-512-1024, two
# frames) in 1.83 s. ACT's transformer at 256 wide, 1024 feed-forward, 2 encoder and 2 VAE-encoder layers steps
# in 0.64 s; diffusion's U-Net at 64-128-256 on one frame (CT-VAM's input) in 0.66 s (two frames: 1.04 s).
# Chunks fit 50-step Fetch episodes and run as CT-VAM's, 8 actions executed: ACT's chunk is 8 (its default 100
# would run a whole episode open loop); diffusion's horizon 16, and it keeps every frame (its default drops the
# last 7 of each episode, all of a reach episode) and samples with DDIM in 8 steps, as the paper compares. No
# entry augments its images (CT-VAM's recipe has no random shift; diffusion's random crop is off by default).
# Their optimiser presets are set for runs of 100k steps, which a CPU budget is not: ACT's constant lr 1e-5 moves
# its weights little in hundreds of steps, so it trains at 1e-4 (diffusion's and CT-VAM's paper preset's), and
# diffusion warms up for 150 steps, the share of its run that CT-VAM's 500 are of CT-VAM's at equal minutes
# (its preset's 500 would be most of a run).
POLICIES = {
    "ctvam": RECIPES["plan40"],
    "ctvam_aux": RECIPES["aux"],
    "diffusion": Entry(
        "Diffusion",
        [
            "--policy.type=diffusion", *RANDOM_RESNET, "--policy.use_group_norm=true", "--policy.down_dims=[64,128,256]",
            "--policy.n_obs_steps=1", "--policy.horizon=16", "--policy.n_action_steps=8", "--policy.drop_n_last_frames=0",
            "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=8", "--policy.scheduler_warmup_steps=150",
        ],
    ),
    "act": Entry(
        "ACT",
        [
            "--policy.type=act", *RANDOM_RESNET, "--policy.chunk_size=8", "--policy.n_action_steps=8", "--policy.dim_model=256",
            "--policy.dim_feedforward=1024", "--policy.n_encoder_layers=2", "--policy.n_vae_encoder_layers=2",
            "--policy.optimizer_lr=1e-4", "--policy.optimizer_lr_backbone=1e-4",
        ],
    ),
}

# The paper's ablations on the main job's recipe (pixels alone, the plan target), each one switch away from
# its default CT-VAM (TARS, N_q = 32, learnable queries).
ABLATIONS = {
    "tars": Entry("TARS, N_q=32 (default)", _MAIN_JOB),
    "shared_softmax": Entry("shared softmax", [*_MAIN_JOB, "--policy.attention=shared_softmax"]),
    "nq4": Entry("N_q=4", [*_MAIN_JOB, "--policy.num_action_queries=4"]),
    "nq64": Entry("N_q=64", [*_MAIN_JOB, "--policy.num_action_queries=64"]),
    "fixed_queries": Entry("fixed queries", [*_MAIN_JOB, "--policy.learnable_action_queries=false"]),
    "plain": Entry("no TARS (plain flow matching)", [*_MAIN_JOB, "--policy.attention=plain"]),
}

# Recipes are chosen on the validation seeds and reported on the test seeds, which no choice used; the
# recordings use seeds below 1000.
EVAL_SEEDS = {"validation": 1000, "test": 200000}
TRAINING_SEEDS = (1000, 2000, 3000)


@dataclass(frozen=True)
class Budget:
    dataset_repo_id: str
    dataset_root: Path
    steps: int
    batch_size: int
    tasks: str
    n_episodes: int
    seeds: tuple[int, ...] = TRAINING_SEEDS  # one training draw per seed
    eval_seeds: dict[str, int] | None = None  # seed set name -> its first seed; None: EVAL_SEEDS
    # Equal wall-clock training minutes instead of equal steps: each entry's steps come from a timed probe.
    minutes: float | None = None

    def __post_init__(self):
        if self.minutes is not None and self.minutes <= 0:
            raise ValueError(f"--minutes must be positive, got {self.minutes}.")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds must name at least one training seed, each once, got {list(self.seeds)}.")
        if self.eval_seeds is None:
            object.__setattr__(self, "eval_seeds", dict(EVAL_SEEDS))


# A probe of this many steps times the last log interval: start-up and the loader's first batches fall before it.
PROBE_STEPS, PROBE_LOG_FREQ = 40, 20
# glibc's malloc keeps freed memory in the trainer instead of faulting it in again at every step (as the
# main job trains; docs/benchmarks.md, b).
TRAIN_ENV = {"GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=1073741824:glibc.malloc.trim_threshold=4294967296"}


def run_logged(cmd: list[str], log: Path, env: dict[str, str] | None = None) -> None:
    with log.open("w") as f:
        result = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False, env={**os.environ, **(env or {})})
    if result.returncode:
        raise RuntimeError(f"{cmd[0]} failed (exit {result.returncode}); see {log}")


def _train_cmd(entry: Entry, budget: Budget, dataset_root: Path, steps: int, seed: int, output_dir: Path, bin_dir: Path,
               log_freq: int = 100, save: bool = True, save_freq: int | None = None) -> list[str]:
    return [
        str(bin_dir / "lerobot-train"), *entry.train_args, "--policy.push_to_hub=false",
        "--policy.device=cpu", f"--dataset.repo_id={budget.dataset_repo_id}",
        f"--dataset.root={dataset_root}", f"--steps={steps}",
        f"--batch_size={budget.batch_size}", f"--seed={seed}", "--num_workers=1",
        f"--log_freq={log_freq}", f"--save_freq={save_freq or steps}", f"--save_checkpoint={str(save).lower()}",
        f"--output_dir={output_dir}", "--trackio.enable=false",
    ]


def step_seconds(train_log: str) -> float:
    """Seconds per training step in lerobot-train's last logged interval: its step_s (waiting for data,
    preprocessing and the update)."""
    logged = re.findall(r" step_s:([0-9.]+)", train_log)
    if not logged:
        raise RuntimeError("lerobot-train logged no step times (step_s)")
    return float(logged[-1])


def plan_steps(name: str, entry: Entry, budget: Budget, out: Path, bin_dir: Path) -> int:
    """The entry's training steps: the budget's, or as many as its probe says fit the budget's minutes.
    Kept in ``<run>/steps.txt``, so a rerun trains the same steps; the benchmark probes every entry before
    training any, so all probes see the same machine. Every draw of an entry trains the same steps."""
    if budget.minutes is None:
        return budget.steps
    run_dir = out / name
    steps_file = run_dir / "steps.txt"
    if not steps_file.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / "probe"
        dataset_root = training_dataset(entry, budget, out, bin_dir)
        cmd = _train_cmd(entry, budget, dataset_root, PROBE_STEPS, budget.seeds[0], probe, bin_dir, PROBE_LOG_FREQ, save=False)
        run_logged(cmd, run_dir / "probe.log", TRAIN_ENV)
        shutil.rmtree(probe, ignore_errors=True)  # lerobot-train writes nothing there without checkpoints
        steps_file.write_text(f"{max(1, int(budget.minutes * 60 / step_seconds((run_dir / 'probe.log').read_text())))}\n")
    return int(steps_file.read_text())


def training_dataset(entry: Entry, budget: Budget, out: Path, bin_dir: Path) -> Path:
    """The dataset an entry trains on. A policy that does not take the sim-only positions as a training
    target (CT-VAM's aux_target_key) would take them as an input the env never gives: it gets a copy
    without them, made by lerobot-edit-dataset. CT-VAM never takes them as an input, so it trains on the
    recording itself."""
    meta = LeRobotDatasetMetadata(budget.dataset_repo_id, root=budget.dataset_root)
    if OBS_ENV_STATE not in meta.features or entry.is_ctvam:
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


def lerobot_eval(weights: Path, extra_args: list[str], tasks: str, n_episodes: int, first_seed: int, eval_dir: Path, bin_dir: Path) -> dict[str, dict]:
    """lerobot-eval of one checkpoint on the Fetch tasks from one seed (reused when its eval_info.json is
    there): its figures per task (pc_success, n_success, n_episodes, ...)."""
    eval_info = eval_dir / "eval_info.json"
    if not eval_info.exists():
        shutil.rmtree(eval_dir, ignore_errors=True)
        run_logged(
            [
                str(bin_dir / "lerobot-eval"), f"--policy.path={weights}",
                *extra_args, "--env.type=fetch", f"--env.task={tasks}", f"--eval.n_episodes={n_episodes}",
                "--eval.batch_size=1", f"--seed={first_seed}", f"--output_dir={eval_dir}",
            ],
            eval_dir.with_suffix(".log"),
        )
    groups = json.loads(eval_info.read_text())["per_group"]
    return {task: groups[task] for task in tasks.split(",")}


def _evaluate(weights: Path, extra_args: list[str], budget: Budget, first_seed: int, eval_dir: Path, bin_dir: Path) -> dict[str, float]:
    """Success % per task of one checkpoint on one seed set."""
    groups = lerobot_eval(weights, extra_args, budget.tasks, budget.n_episodes, first_seed, eval_dir, bin_dir)
    return {task: group["pc_success"] for task, group in groups.items()}


def train_and_eval(name: str, entry: Entry, budget: Budget, steps: int, out: Path, bin_dir: Path, progress=None) -> dict:
    """Train one draw of an entry per training seed and evaluate each on every seed set; the entry's row:
    label, steps, mean training minutes, and ``success[seed_set][task]``, one % per draw in seed order.
    An equal-minutes budget also evaluates each draw's halfway checkpoint on the test seeds: the row's
    ``curve`` holds, per draw, ``(training minutes, success % per task)`` for both checkpoints."""
    success = {seed_set: {task: [] for task in budget.tasks.split(",")} for seed_set in budget.eval_seeds}
    train_seconds, curve = [], []
    for seed in budget.seeds:
        draw = out / name / f"seed_{seed}"
        timing = draw / "train_seconds.txt"
        checkpoint_minutes = draw / "checkpoint_minutes.json"
        if not timing.exists():
            shutil.rmtree(draw, ignore_errors=True)
            draw.mkdir(parents=True)
            dataset_root = training_dataset(entry, budget, out, bin_dir)
            start, started_at = time.perf_counter(), time.time()
            # An equal-minutes draw also keeps its halfway checkpoint, for success against training minutes
            # (lerobot-train saves every save_freq steps and at the last).
            save_freq = (steps + 1) // 2 if budget.minutes is not None else steps
            cmd = _train_cmd(entry, budget, dataset_root, steps, seed, draw / "train", bin_dir, save_freq=save_freq)
            run_logged(cmd, draw / "train.log", TRAIN_ENV)
            # Each checkpoint's training minutes: its weights' write time since the trainer started.
            written = {d.name: (d / "pretrained_model/model.safetensors").stat().st_mtime for d in (draw / "train/checkpoints").glob("[0-9]*")}
            checkpoint_minutes.write_text(json.dumps({step: (t - started_at) / 60 for step, t in sorted(written.items())}))
            timing.write_text(f"{time.perf_counter() - start:.0f}\n")
        train_seconds.append(int(timing.read_text()))
        # CT-VAM samples in fp32 eager torch here, whatever its default backend would choose on this CPU
        # (bf16 moves the actions), so that every draw is evaluated the same way.
        fp32 = ["--policy.inference_backend=torch"] if entry.is_ctvam else []
        # EMA runs save the averaged weights beside the live ones; LeRobot evaluates and pushes those.
        last = draw / "train/checkpoints/last"
        weights = last / "pretrained_model_ema" if (last / "pretrained_model_ema").is_dir() else last / "pretrained_model"
        for seed_set, first_seed in budget.eval_seeds.items():
            for task, rate in _evaluate(weights, fp32, budget, first_seed, draw / f"eval_{seed_set}", bin_dir).items():
                success[seed_set][task].append(rate)
        if budget.minutes is not None and "test" in budget.eval_seeds:
            minutes = json.loads(checkpoint_minutes.read_text())
            *earlier, final = sorted(minutes)
            points = [
                (minutes[step], _evaluate(draw / f"train/checkpoints/{step}/pretrained_model", fp32, budget,
                                          budget.eval_seeds["test"], draw / f"eval_test_step_{step}", bin_dir))
                for step in earlier
            ]
            curve.append([*points, (minutes[final], {task: rates[-1] for task, rates in success["test"].items()})])
        if progress is not None:
            progress.update()
    row = {"label": entry.label, "success": success, "steps": steps, "train_min": mean(train_seconds) / 60}
    return {**row, "curve": curve} if curve else row


def _rate_with_interval(percent: float, n: int) -> str:
    low, high = percent_interval(percent, n)
    return f"{percent:.0f} [{low:.0f}, {high:.0f}]"


def _mean_and_range(rates: list[float], range_digits: int = 0) -> str:
    return f"{mean(rates):.1f} ({min(rates):.{range_digits}f}-{max(rates):.{range_digits}f})"


def _task_mean_and_range(per_draw: list[Sequence[float]]) -> str:
    """The mean over the tasks, per draw; then their mean and range (one decimal: targets compare these ranges)."""
    return _mean_and_range([mean(rates) for rates in per_draw], range_digits=1)


def table(rows: list[dict], budget: Budget) -> str:
    """Per entry and seed set, the mean success over the draws with their range; then every draw with its
    Wilson interval."""
    tasks = budget.tasks.split(",")
    length = f"{budget.minutes:g} training minutes" if budget.minutes is not None else f"{budget.steps} steps"
    seed_sets = ", ".join(f"{name} seeds {first}..{first + budget.n_episodes - 1}" for name, first in budget.eval_seeds.items())
    lines = [
        (
            f"Same dataset (`{budget.dataset_repo_id}`), {length} at batch {budget.batch_size}, one training draw "
            f"per seed ({', '.join(map(str, budget.seeds))}); lerobot-eval on {budget.n_episodes} episodes per "
            f"task on the {seed_sets}. Success %: the mean over the draws (their min-max); mean %: each draw's "
            "mean over the tasks, then their mean (min-max). Random initial weights for every vision encoder."
        ),
        "",
        f"| policy | seeds | {' | '.join(f'{t} %' for t in tasks)} | mean % | steps | train min |",
        f"|---|---|{'---|' * len(tasks)}---|---|---|",
    ]
    for row in rows:
        for seed_set, per_task in row["success"].items():
            cells = " | ".join(_mean_and_range(per_task[t]) for t in tasks)
            overall = _task_mean_and_range(list(zip(*(per_task[t] for t in tasks), strict=True)))  # per draw
            lines.append(f"| {row['label']} | {seed_set} | {cells} | {overall} | {row['steps']} | {row['train_min']:.1f} |")
    lines += [
        "",
        "Each draw, success % [Wilson 95% interval]:",
        "",
        f"| policy | training seed | seeds | {' | '.join(f'{t} %' for t in tasks)} |",
        f"|---|---|---|{'---|' * len(tasks)}",
    ]
    for row in rows:
        for i, seed in enumerate(budget.seeds):
            for seed_set, per_task in row["success"].items():
                cells = " | ".join(_rate_with_interval(per_task[t][i], budget.n_episodes) for t in tasks)
                lines.append(f"| {row['label']} | {seed} | {seed_set} | {cells} |")
    curves = [row for row in rows if "curve" in row]
    if curves:
        lines += [
            "",
            "Test seeds at each checkpoint, success %: the mean over the draws (their min-max):",
            "",
            f"| policy | training min | {' | '.join(f'{t} %' for t in tasks)} | mean % |",
            f"|---|---|{'---|' * len(tasks)}---|",
        ]
        for row in curves:
            for points in zip(*row["curve"], strict=True):  # one (minutes, rates) per draw
                cells = " | ".join(_mean_and_range([rates[t] for _, rates in points]) for t in tasks)
                overall = _task_mean_and_range([[rates[t] for t in tasks] for _, rates in points])
                lines.append(f"| {row['label']} | {mean(m for m, _ in points):.1f} | {cells} | {overall} |")
    return "\n".join(lines)
