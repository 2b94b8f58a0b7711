"""``ctvam-record``: scripted-expert demonstrations in the Fetch suite, written as a LeRobotDataset (v3).

    ctvam-record --env.type=fetch --tasks=reach,push,pick_and_place --episodes_per_task=50 \\
        --repo_id=local/fetch_mt --root=DIR --seed=0 [--env.observation_height=64 --env.observation_width=64] \\
        [--num_workers=2]

Only successful expert episodes are kept (failed ones are dropped and counted); episode seeds run
``seed, seed+1, ...`` per task until enough succeed, so the same seed gives the same dataset. Frames
use the keys, dtypes, image size and fps that ``--env.type=fetch`` gives lerobot-eval.

Ctrl-C (SIGINT) and SIGTERM stop the recording after the episode being written, if any, and leave the
episodes saved so far as a readable dataset (the one being recorded is dropped); the same command with
``--resume=true`` then records the rest, from the seeds where it stopped (``meta/ctvam_record.json``).
"""

import contextlib
import json
import multiprocessing
import os
import queue
import shutil
import signal
import sys
import tempfile
from collections import Counter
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
from lerobot_ctvam.envs.fetch import TASK_DESCRIPTIONS, FetchEnv, parse_tasks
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
    # Continue an interrupted recording in root (same flags; the episode counts may grow): each task goes on
    # from the seed where it stopped, so the episodes are those of an uninterrupted run.
    resume: bool = False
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
        if self.resume and self.overwrite:
            raise ValueError("--resume=true continues the dataset in root and --overwrite=true replaces it: choose one.")
        if _is_non_empty_dir(self.dataset_root) and not (self.overwrite or self.resume):
            raise ValueError(
                f"Output directory {self.dataset_root} is not empty; pass --overwrite=true to replace it, or "
                "--resume=true to continue a recording that was interrupted."
            )

    def episodes_for(self, task: str) -> int:
        return self.episodes.get(task, self.episodes_per_task)

    @property
    def dataset_root(self) -> Path:
        return Path(self.root) if self.root is not None else HF_LEROBOT_HOME / self.repo_id


class RecordError(ValueError):
    """A recording that cannot go on as asked (the command line prints it without a traceback)."""


class Interrupts:
    """SIGINT and SIGTERM end a recording as Ctrl-C does (a KeyboardInterrupt, so the dataset is finalised
    and the episodes saved so far stay readable), but never while an episode is being written: there the
    signal waits for the end of the write (`deferred`). Installed by the command line (and its workers)."""

    def __init__(self):
        self.signum: int | None = None  # the first signal received
        self.pending = False  # received inside `deferred`, raised at its end
        self._depth = 0

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._handle)

    def _handle(self, signum, frame) -> None:
        self.signum = self.signum or signum
        if self._depth:
            self.pending = True
        else:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def deferred(self):
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self.pending and not self._depth:
            self.pending = False
            raise KeyboardInterrupt


INTERRUPTS = Interrupts()
# Where each task's recording stands (episodes kept and dropped, so the next seed), beside LeRobot's metadata.
PROGRESS_FILE = "meta/ctvam_record.json"


def recording_settings(cfg: "RecordConfig") -> dict[str, Any]:
    """What makes the episodes: a resumed recording must have the same (episode counts may differ)."""
    return json.loads(json.dumps({
        "tasks": parse_tasks(cfg.tasks), "seed": cfg.seed, "video": cfg.video, "positions": cfg.positions,
        "action_noise": cfg.action_noise, "max_attempts_per_episode": cfg.max_attempts_per_episode,
        "fps": cfg.env.fps, **{k: v for k, v in cfg.env.gym_kwargs.items() if not k.startswith("visualization")},
    }))  # fmt: skip


def _write_progress(root: Path, cfg: "RecordConfig", progress: dict[str, dict[str, int]]) -> None:
    path = root / PROGRESS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".json.tmp")
    temporary.write_text(json.dumps({"settings": recording_settings(cfg), "tasks": progress}, indent=2))
    os.replace(temporary, path)  # atomic: a kill leaves the old file or the new one


def read_progress(cfg: "RecordConfig") -> dict[str, dict[str, int]]:
    """The progress of the interrupted recording in cfg's root, checked against its settings and episodes."""
    root = cfg.dataset_root
    if not (root / "meta" / "info.json").is_file():
        raise RecordError(f"--resume=true: {root} holds no dataset to resume (no meta/info.json); record without --resume.")
    path = root / PROGRESS_FILE
    if not path.is_file():
        raise RecordError(
            f"--resume=true: {root} has no {PROGRESS_FILE}, so where each task's expert seeds stopped is unknown "
            "(was it recorded by ctvam-record?)."
        )
    saved = json.loads(path.read_text())
    now = recording_settings(cfg)
    differ = sorted(k for k in set(saved["settings"]) | set(now) if saved["settings"].get(k) != now.get(k))
    if differ:
        changes = "; ".join(f"{k}: recorded {saved['settings'].get(k)!r}, now {now.get(k)!r}" for k in differ)
        raise RecordError(f"--resume=true: {root} was recorded with other settings ({changes}). Resume with the same flags.")
    try:
        episodes = LeRobotDatasetMetadata(cfg.repo_id, root=root).episodes
    except Exception as error:  # pyarrow's, LeRobot's: a file without its footer
        raise RecordError(
            f"--resume=true: the dataset in {root} cannot be read ({type(error).__name__}: {error}); a recording "
            "killed without the chance to finalise (SIGKILL, power loss) leaves its open files unreadable."
        ) from error
    counts = Counter(task for tasks in (episodes["tasks"] if episodes is not None else []) for task in tasks)
    for task, state in saved["tasks"].items():
        if counts[TASK_DESCRIPTIONS[task]] != state["kept"]:
            raise RecordError(
                f"--resume=true: {PROGRESS_FILE} counts {state['kept']} {task} episodes but the dataset in {root} "
                f"holds {counts[TASK_DESCRIPTIONS[task]]}: it was not left by an interrupted ctvam-record."
            )
    return saved["tasks"]


def saved_episodes(root: Path) -> int:
    """Episodes of the (finalised) dataset in root, 0 if there is none."""
    try:
        return json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
    except (OSError, ValueError, KeyError):
        return 0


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


def record_tasks(
    cfg: RecordConfig,
    tasks: list[str],
    root: Path,
    report: Callable[[str | None], None],
    progress: dict[str, dict[str, int]] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> None:
    """Record ``tasks`` in order into a new dataset at ``root``, or, given the ``progress`` of an
    interrupted recording there, on from where each task stopped; ``report(None)`` after each kept
    episode and ``report(line)`` for each task's summary. ``should_stop()`` is asked before each episode
    (a KeyboardInterrupt when true), and the progress is saved with each episode."""
    env_cfg: FetchEnvConfig = cfg.env
    # The recorder decodes no video; naming PyAV skips LeRobot's torchcodec probe and its page of
    # warnings on machines where torchcodec's FFmpeg libraries are missing.
    if progress is None:
        progress = {}
        dataset = LeRobotDataset.create(
            repo_id=cfg.repo_id,
            fps=env_cfg.fps,
            features=env_cfg.dataset_features(video=cfg.video, positions=cfg.positions),
            root=root,
            robot_type="fetch",
            use_videos=cfg.video,
            video_backend="pyav",
        )
    else:
        dataset = LeRobotDataset.resume(cfg.repo_id, root=root, video_backend="pyav")
    try:
        for task in tasks:
            done = progress.setdefault(task, {"kept": 0, "dropped": 0})
            kept, dropped = done["kept"], done["dropped"]
            wanted = cfg.episodes_for(task)
            if kept >= wanted:
                continue
            env = FetchEnv(task, **env_cfg.gym_kwargs)
            try:
                while kept < wanted:
                    if should_stop():
                        raise KeyboardInterrupt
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
                    with INTERRUPTS.deferred():  # an episode and its progress are written whole or not at all
                        # In-process encoding: for a few 96 px frames, starting LeRobot's per-episode process
                        # pool costs more than the encoding itself (100 reach episodes: 22 s instead of 32 s).
                        dataset.save_episode(parallel_encoding=False)
                        kept += 1
                        done.update(kept=kept, dropped=dropped)
                        _write_progress(root, cfg, progress)
                    report(None)
            finally:
                env.close()
            report(f"{task}: kept {kept} episodes, dropped {dropped} failed expert episodes")
    finally:
        with INTERRUPTS.deferred():
            dataset.finalize()


def _record_shard(cfg: RecordConfig, task: str, root: Path, reports: queue.Queue, stop) -> None:
    # A spawned worker starts without the parent's settings.
    quiet_video_encoders()
    datasets.disable_progress_bars()
    INTERRUPTS.install()
    record_tasks(cfg, [task], root, reports.put, should_stop=stop.is_set)


def _record_in_parallel(cfg: RecordConfig, tasks: list[str], root: Path, workers: int, report: Callable) -> None:
    """One worker process per task, each into its own dataset, then
    LeRobot's aggregation merges them in task order: the same episodes, in the same order, as one process.
    A signal to this process stops the workers after their current episodes and merges what they saved."""
    shards = Path(tempfile.mkdtemp(prefix=f".{root.name}-shards-", dir=root.parent))
    try:
        # A signal is held until the shards are merged (then raised): the loop below passes it on.
        with INTERRUPTS.deferred():
            # spawn: MuJoCo's rendering contexts and torch's threads do not survive a fork.
            context = multiprocessing.get_context("spawn")
            with context.Manager() as manager, ProcessPoolExecutor(workers, mp_context=context) as pool:
                reports, stop = manager.Queue(), manager.Event()
                jobs = [pool.submit(_record_shard, cfg, task, shards / task, reports, stop) for task in tasks]
                while not all(job.done() for job in jobs):
                    if INTERRUPTS.pending and not stop.is_set():
                        stop.set()
                        report("stopping: the workers finish the episodes they are recording")
                    try:
                        report(reports.get(timeout=0.2))
                    except queue.Empty:
                        pass
                while not reports.empty():
                    report(reports.get())
                stopped = INTERRUPTS.pending or stop.is_set()
                for job in jobs:
                    try:
                        job.result()  # a worker's error, raised here
                    except KeyboardInterrupt:  # a worker stopped (by `stop` or by its own signal)
                        stopped = True
            recorded = [t for t in tasks if saved_episodes(shards / t) > 0]
            if recorded:
                aggregate_datasets(
                    repo_ids=[cfg.repo_id] * len(recorded), aggr_repo_id=cfg.repo_id,
                    roots=[shards / t for t in recorded], aggr_root=root,
                )  # fmt: skip
                progress = {t: json.loads((shards / t / PROGRESS_FILE).read_text())["tasks"][t] for t in recorded}
                _write_progress(root, cfg, progress)
            if stopped:
                INTERRUPTS.pending = True  # raised at the end of `deferred`, as for one process
    finally:
        shutil.rmtree(shards, ignore_errors=True)


def record(cfg: RecordConfig) -> LeRobotDatasetMetadata:
    # LeRobot writes each PNG episode through datasets.map (one bar per episode); the merge reads every shard so too.
    datasets.disable_progress_bars()
    tasks = parse_tasks(cfg.tasks)
    root = cfg.dataset_root
    resumed = read_progress(cfg) if cfg.resume else None
    if resumed is None:
        _prepare_root(root, cfg.overwrite)
    root.parent.mkdir(parents=True, exist_ok=True)
    already = sum(min(resumed.get(t, {}).get("kept", 0), cfg.episodes_for(t)) for t in tasks) if resumed else 0
    progress = tqdm(
        total=sum(cfg.episodes_for(t) for t in tasks), initial=already, desc="recording episodes", unit="ep"
    )

    def report(line: str | None) -> None:
        if line is None:
            progress.update()
        else:
            tqdm.write(line)

    try:
        # A resumed recording appends to one dataset: one process.
        workers = 1 if resumed is not None else min(cfg.num_workers, len(tasks))
        if workers == 1:
            record_tasks(cfg, tasks, root, report, progress=resumed)
        else:
            _record_in_parallel(cfg, tasks, root, workers, report)
    finally:
        progress.close()
    return LeRobotDatasetMetadata(cfg.repo_id, root=root)


@parser.wrap()
def record_main(cfg: RecordConfig) -> None:
    try:
        meta = record(cfg)
    except KeyboardInterrupt:
        signum = INTERRUPTS.signum or signal.SIGINT
        print(
            f"ctvam-record: stopped by {signal.Signals(signum).name}: the {saved_episodes(cfg.dataset_root)} episodes "
            f"saved so far in {cfg.dataset_root} form a readable dataset (an episode being recorded was dropped); "
            "run the same command with --resume=true to record the rest.",
            file=sys.stderr,
        )
        sys.exit(128 + signum)
    print(f"Wrote {meta.total_episodes} episodes ({meta.total_frames} frames) to {meta.root}")


def main() -> None:
    quiet_video_encoders()
    INTERRUPTS.install()
    try:
        record_main()
    except draccus.utils.ParsingError as e:
        # Bad flags surface as ParsingError wrapping our ValueError: print the message, not the traceback.
        sys.exit(f"ctvam-record: error: {e.__cause__ or e}")
    except RecordError as e:  # e.g. --resume=true on a recording of other settings
        sys.exit(f"ctvam-record: error: {e}")


if __name__ == "__main__":
    main()
