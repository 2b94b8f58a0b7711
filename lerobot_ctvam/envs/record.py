"""``ctvam-record``: scripted-expert demonstrations in the Fetch suite, written as a LeRobotDataset (v3).

    ctvam-record --env.type=fetch --tasks=reach,push,pick_and_place --episodes_per_task=50 \\
        --repo_id=local/fetch_mt --root=DIR --seed=0 [--env.observation_height=64 --env.observation_width=64] \\
        [--num_workers=2]

Only successful expert episodes are kept (failed ones are dropped and counted); episode seeds run
``seed, seed+1, ...`` per task until enough succeed, so the same seed gives the same dataset. Frames
use the keys, dtypes, image size and fps that ``--env.type=fetch`` gives lerobot-eval.
"""

import multiprocessing
import queue
import shutil
import sys
import tempfile
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import datasets
import draccus
import numpy as np
from lerobot.configs import parser
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, HF_LEROBOT_HOME, OBS_ENV_STATE
from tqdm import tqdm

from lerobot_ctvam.envs.configuration_fetch import FetchEnvConfig
from lerobot_ctvam.envs.fetch import FetchEnv, parse_tasks
from lerobot_ctvam.envs.fetch_experts import make_expert, run_expert_episode
from lerobot_ctvam.envs.quiet import quiet_video_encoders


@dataclass
class RecordConfig:
    env: EnvConfig = field(default_factory=FetchEnvConfig)
    # Comma-separated Fetch tasks to record; defaults to --env.task.
    tasks: str | None = None
    episodes_per_task: int = 50
    # Per-task counts overriding episodes_per_task, e.g. --episodes='{reach: 200}' (reach episodes are short).
    episodes: dict[str, int] = field(default_factory=dict)
    repo_id: str = "local/fetch_mt"
    # Dataset directory; defaults to $HF_LEROBOT_HOME/<repo_id>.
    root: Path | None = None
    seed: int = 0
    # Replace a non-empty root instead of refusing to write there.
    overwrite: bool = False
    # Cameras as AV1 video (small files) or as lossless PNG frames. The codec blurs exactly the small,
    # sharp things a policy must find (block and target edges), and decoding video costs the trainer a core.
    video: bool = False
    # Also store the block and goal positions (observation.environment_state) for training-only targets;
    # the env never observes them, so a policy that takes them as input cannot be evaluated.
    positions: bool = False
    # DART: std of Gaussian noise on the executed motion (dx, dy, dz; 1.0 = 5 cm per step), while the
    # recorded action stays the expert's, so demonstrations show how to return to the expert's path.
    action_noise: float = 0.0
    # Give up on a task after this many episode attempts per kept episode.
    max_attempts_per_episode: int = 3
    # Processes recording tasks side by side (one task each), merged in task order: the dataset is the
    # same as with one.
    num_workers: int = 1

    def __post_init__(self):
        if not isinstance(self.env, FetchEnvConfig):
            raise ValueError(f"ctvam-record records the Fetch suite only (--env.type=fetch), got {self.env.type!r}.")
        if self.tasks is None:
            self.tasks = self.env.task
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be at least 1, got {self.episodes_per_task}.")
        unknown = sorted(set(self.episodes) - set(parse_tasks(self.tasks)))
        if unknown:
            raise ValueError(f"--episodes names {unknown}, which are not among the recorded tasks {self.tasks}.")
        if self.action_noise < 0:
            raise ValueError(f"action_noise is a standard deviation and cannot be negative, got {self.action_noise}.")
        if self.num_workers < 1:
            raise ValueError(f"num_workers must be at least 1, got {self.num_workers}.")
        if any(n < 1 for n in self.episodes.values()):
            raise ValueError(f"Every per-task episode count must be at least 1, got {self.episodes}.")
        for task in parse_tasks(self.tasks):
            make_expert(task)  # fail now, not after recording the other tasks
        if _is_non_empty_dir(self.dataset_root) and not self.overwrite:
            raise ValueError(f"Output directory {self.dataset_root} is not empty; pass --overwrite=true to replace it.")

    def episodes_for(self, task: str) -> int:
        return self.episodes.get(task, self.episodes_per_task)

    @property
    def dataset_root(self) -> Path:
        return Path(self.root) if self.root is not None else HF_LEROBOT_HOME / self.repo_id


def observation_to_frame(observation: dict[str, Any], env_cfg: FetchEnvConfig) -> dict[str, np.ndarray]:
    """Map one FetchEnv observation onto dataset keys, the way lerobot-eval maps it onto policy keys."""
    frame = {env_cfg.features_map[f"pixels/{view}"]: image for view, image in observation["pixels"].items()}
    frame[env_cfg.features_map["agent_pos"]] = observation["agent_pos"]
    return frame


def _is_non_empty_dir(path: Path) -> bool:
    if path.exists() and not path.is_dir():
        raise ValueError(f"Output path {path} exists and is not a directory.")
    return path.exists() and any(path.iterdir())


def _prepare_root(root: Path, overwrite: bool) -> None:
    if _is_non_empty_dir(root):
        if not overwrite:
            raise ValueError(f"Output directory {root} is not empty; pass --overwrite=true to replace it.")
        shutil.rmtree(root)
    elif root.exists():
        root.rmdir()  # LeRobotDataset.create wants to make the directory itself


def record_tasks(cfg: RecordConfig, tasks: list[str], root: Path, report: Callable[[str | None], None]) -> None:
    """Record ``tasks`` in order into a new dataset at ``root``; ``report(None)`` after each kept
    episode and ``report(line)`` for each task's summary."""
    env_cfg: FetchEnvConfig = cfg.env
    dataset = LeRobotDataset.create(
        repo_id=cfg.repo_id,
        fps=env_cfg.fps,
        features=env_cfg.dataset_features(video=cfg.video, positions=cfg.positions),
        root=root,
        robot_type="fetch",
        use_videos=cfg.video,
        # The recorder decodes no video; naming PyAV skips LeRobot's torchcodec probe and its page of
        # warnings on machines where torchcodec's FFmpeg libraries are missing.
        video_backend="pyav",
    )
    try:
        for task in tasks:
            env = FetchEnv(task, **env_cfg.gym_kwargs)
            kept = dropped = 0
            wanted = cfg.episodes_for(task)
            try:
                while kept < wanted:
                    if kept + dropped >= cfg.max_attempts_per_episode * wanted:
                        raise RuntimeError(
                            f"The {task} expert succeeded in only {kept} of {kept + dropped} episodes."
                        )
                    steps, success = run_expert_episode(env, seed=cfg.seed + kept + dropped, action_noise=cfg.action_noise)
                    if not success:
                        dropped += 1
                        continue
                    for observation, action, state in steps:
                        frame = observation_to_frame(observation, env_cfg)
                        if cfg.positions:
                            frame[OBS_ENV_STATE] = state.positions
                        dataset.add_frame({**frame, ACTION: action, "task": env.task_description})
                    # In-process encoding: for a few 96 px frames, starting LeRobot's per-episode process
                    # pool costs more than the encoding itself (100 reach episodes: 22 s instead of 32 s).
                    dataset.save_episode(parallel_encoding=False)
                    kept += 1
                    report(None)
            finally:
                env.close()
            report(f"{task}: kept {kept} episodes, dropped {dropped} failed expert episodes")
    finally:
        dataset.finalize()


def _record_shard(cfg: RecordConfig, task: str, root: Path, reports: queue.Queue) -> None:
    # A spawned worker starts without the parent's settings.
    quiet_video_encoders()
    datasets.disable_progress_bars()
    record_tasks(cfg, [task], root, reports.put)


def _record_in_parallel(cfg: RecordConfig, tasks: list[str], root: Path, workers: int, report: Callable) -> None:
    """One worker process per task, each into its own dataset, then
    LeRobot's aggregation merges them in task order: the same episodes, in the same order, as one process."""
    shards = Path(tempfile.mkdtemp(prefix=f".{root.name}-shards-", dir=root.parent))
    try:
        # spawn: MuJoCo's rendering contexts and torch's threads do not survive a fork.
        context = multiprocessing.get_context("spawn")
        with context.Manager() as manager, ProcessPoolExecutor(workers, mp_context=context) as pool:
            reports = manager.Queue()
            jobs = [pool.submit(_record_shard, cfg, task, shards / task, reports) for task in tasks]
            while not all(job.done() for job in jobs):
                try:
                    report(reports.get(timeout=0.2))
                except queue.Empty:
                    pass
            while not reports.empty():
                report(reports.get())
            for job in jobs:
                job.result()  # a worker's error, raised here
        aggregate_datasets(
            repo_ids=[cfg.repo_id] * len(tasks), aggr_repo_id=cfg.repo_id, roots=[shards / t for t in tasks], aggr_root=root
        )
    finally:
        shutil.rmtree(shards, ignore_errors=True)


def record(cfg: RecordConfig) -> LeRobotDatasetMetadata:
    # LeRobot writes each PNG episode through datasets.map (one bar per episode); the merge reads every shard so too.
    datasets.disable_progress_bars()
    tasks = parse_tasks(cfg.tasks)
    root = cfg.dataset_root
    _prepare_root(root, cfg.overwrite)
    root.parent.mkdir(parents=True, exist_ok=True)
    progress = tqdm(total=sum(cfg.episodes_for(t) for t in tasks), desc="recording episodes", unit="ep")

    def report(line: str | None) -> None:
        if line is None:
            progress.update()
        else:
            tqdm.write(line)

    try:
        workers = min(cfg.num_workers, len(tasks))
        if workers == 1:
            record_tasks(cfg, tasks, root, report)
        else:
            _record_in_parallel(cfg, tasks, root, workers, report)
    finally:
        progress.close()
    return LeRobotDatasetMetadata(cfg.repo_id, root=root)


@parser.wrap()
def record_main(cfg: RecordConfig) -> None:
    meta = record(cfg)
    print(f"Wrote {meta.total_episodes} episodes ({meta.total_frames} frames) to {meta.root}")


def main() -> None:
    quiet_video_encoders()
    try:
        record_main()
    except draccus.utils.ParsingError as e:
        # Bad flags surface as ParsingError wrapping our ValueError: print the message, not the traceback.
        sys.exit(f"ctvam-record: error: {e.__cause__ or e}")


if __name__ == "__main__":
    main()
