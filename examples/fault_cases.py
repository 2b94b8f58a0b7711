"""Faults and bad input, case by case: what CT-VAM, its recorder, its runtime and its sims do with each.

    MUJOCO_GL=egl python examples/fault_cases.py [--workdir DIR]

Runs every case of issue 35 (in-process where it can, a subprocess for the kill and hang cases), on a tiny
untrained policy and 32 px Fetch frames, and prints a markdown table: the case, the input, and what was
observed ("clear error: <its first line>", or the documented behaviour). docs/usage.md, "Reliability", holds
the table as this script printed it. Takes a few minutes (most of it starting subprocesses).
"""

import argparse
import contextlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import load_file, save_file

from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime.async_queue import AsyncChunkQueue

IMAGE, STATE_DIM, ACTION_DIM = 32, 6, 4
CAMERAS = ("observation.images.front", "observation.images.wrist")
TASKS = ["reach the target", "push the block", "pick up the block"]
TINY = dict(
    preset="small", device="cpu", image_size=IMAGE, backbone_hidden_size=32, backbone_num_layers=2,
    backbone_num_heads=2, backbone_intermediate_size=64, backbone_patch_size=8, visual_layers=[1, 2],
    dim_model=32, n_heads=4, dim_feedforward=64, num_action_queries=8, chunk_size=8, n_action_steps=8,
)  # fmt: skip
STATS = {
    OBS_STATE: {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
    ACTION: {"min": -torch.ones(ACTION_DIM), "max": torch.ones(ACTION_DIM)},
}
RECORD = [
    "--env.type=fetch", f"--env.observation_height={IMAGE}", f"--env.observation_width={IMAGE}",
    "--tasks=push", "--episodes_per_task=10", "--seed=0",
]  # fmt: skip

ROWS: list[tuple[str, str, str]] = []
WORKDIR = Path()


def tiny_config(**overrides) -> CTVAMConfig:
    features = {key: PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)) for key in CAMERAS}
    features[OBS_STATE] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    return CTVAMConfig(
        input_features=features, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **{**TINY, "tasks": list(TASKS), **overrides},
    )  # fmt: skip


def observation(batch_size: int = 1, state=None) -> dict:
    """A raw observation as a LeRobot runtime hands it to the preprocessor."""
    obs = {key: torch.rand(batch_size, 3, IMAGE, IMAGE) for key in CAMERAS}
    obs[OBS_STATE] = torch.randn(batch_size, STATE_DIM) if state is None else state
    return {**obs, "task": [TASKS[1]] * batch_size}


def first_line(text: str) -> str:
    line = str(text).strip().splitlines()[0] if str(text).strip() else ""
    return line.replace(str(WORKDIR), "<tmp>").replace("|", "\\|")


def case(name: str, given: str, run: Callable[[], str]) -> None:
    """One row: the error ``run`` raised, or what it returned (a documented behaviour)."""
    try:
        observed = run()
    except Exception as error:  # noqa: BLE001  (the point is to show it)
        observed = f"clear error: {type(error).__name__}: {first_line(error)}"
    ROWS.append((name, given, observed))
    print(f"  {name}: {observed[:140]}", file=sys.stderr, flush=True)


def fresh_checkpoint(name: str) -> Path:
    path = WORKDIR / name
    shutil.copytree(WORKDIR / "checkpoint", path)
    return path


def make_checkpoint() -> tuple[CTVAMPolicy, object]:
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config())
    pre, post = make_pre_post_processors(policy.config, dataset_stats=STATS)
    for part in (policy, pre, post):
        part.save_pretrained(WORKDIR / "checkpoint")
    return policy, pre


# ----- 1. the recorder killed or crashing ---------------------------------------------------------------


def episodes_in(root: Path) -> int:
    try:
        return json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
    except (OSError, ValueError, KeyError):
        return 0


def recorder_cases() -> None:
    root = WORKDIR / "killed"
    cli = str(Path(sys.executable).with_name("ctvam-record"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen([cli, *RECORD, f"--root={root}"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    while episodes_in(root) < 3 and child.poll() is None:
        time.sleep(0.05)
    child.send_signal(signal.SIGTERM)
    _, stderr = child.communicate(timeout=300)

    def killed() -> str:
        dataset = LeRobotDataset("local/fetch_mt", root=root)
        return (
            f"documented behaviour: exit {child.returncode}, \"{first_line(stderr.strip().splitlines()[-1])}\"; "
            f"LeRobotDataset reads {dataset.meta.total_episodes} episodes ({len(dataset)} frames)"
        )

    case("recorder killed (SIGTERM)", "`ctvam-record --tasks=push --episodes_per_task=10`, SIGTERM after 3 episodes", killed)

    def rerun() -> str:
        result = subprocess.run([cli, *RECORD, f"--root={root}"], capture_output=True, text=True, env=env, timeout=300)
        return f"clear error: exit {result.returncode}, {first_line(result.stderr.strip().splitlines()[-1])}"

    case("re-run without --resume", "the same command again", rerun)

    def resume() -> str:
        result = subprocess.run([cli, *RECORD, f"--root={root}", "--resume=true"], capture_output=True, text=True, env=env, timeout=600)
        reference = WORKDIR / "uninterrupted"
        subprocess.run([cli, *RECORD, f"--root={reference}"], capture_output=True, text=True, env=env, timeout=600, check=True)
        a, b = (LeRobotDataset("local/fetch_mt", root=r).hf_dataset.with_format("numpy") for r in (root, reference))
        same = all(np.array_equal(np.stack(a[k]), np.stack(b[k])) for k in (OBS_STATE, ACTION, "episode_index"))
        return (
            f"documented behaviour: exit {result.returncode}, {episodes_in(root)} episodes; states, actions and "
            f"episode indices {'identical to' if same else 'DIFFERENT from'} an uninterrupted run's"
        )

    case("resume", "the same command with `--resume=true`", resume)

    def crash() -> str:
        from lerobot_ctvam.envs import record as recorder

        crashed = WORKDIR / "crashed"
        run, calls = recorder.run_expert_episode, []

        def crash_on_the_fourth(*args, **kwargs):
            calls.append(1)
            if len(calls) == 4:
                raise RuntimeError("the simulator crashed")
            return run(*args, **kwargs)

        recorder.run_expert_episode = crash_on_the_fourth
        try:
            recorder.record(recorder.draccus.parse(recorder.RecordConfig, args=[*RECORD, f"--root={crashed}"]))
        except RuntimeError as error:
            raised = error
        finally:
            recorder.run_expert_episode = run
        dataset = LeRobotDataset("local/fetch_mt", root=crashed)
        return f"documented behaviour: `{raised}` raised; LeRobotDataset reads the {dataset.meta.total_episodes} episodes saved before it"

    case("recorder crashes between episodes", "an exception in the 4th expert episode (in-process)", crash)


# ----- 2. edited checkpoints ---------------------------------------------------------------------------


def checkpoint_cases() -> None:
    def reordered() -> str:
        path = fresh_checkpoint("reordered")
        file = path / "policy_preprocessor.json"
        saved = json.loads(file.read_text())
        for step in saved["steps"]:
            if step["registry_name"] == "ctvam_task_id":
                step["config"]["tasks"] = step["config"]["tasks"][::-1]
        file.write_text(json.dumps(saved))
        CTVAMPolicy.from_pretrained(path)
        return "silently loaded"

    case("task list reordered", "only the `ctvam_task_id` step's `tasks` in policy_preprocessor.json", reordered)

    def reordered_processors() -> str:
        make_pre_post_processors(tiny_config(), pretrained_path=str(WORKDIR / "reordered"))
        return "silently loaded"

    case("task list reordered (processors alone)", "the same file, `make_pre_post_processors(pretrained_path=...)`", reordered_processors)

    path = fresh_checkpoint("no_digest")
    tensors = load_file(path / "model.safetensors")
    del tensors["fingerprint_digest"]
    save_file(tensors, path / "model.safetensors", metadata={"format": "pt"})
    case("digest removed", "`fingerprint_digest` deleted from model.safetensors", lambda: CTVAMPolicy.from_pretrained(path) and "loaded")

    def opted_out() -> str:
        policy = CTVAMPolicy.from_pretrained(path, allow_missing_fingerprint=True)
        return f"documented behaviour: loads, tasks taken from config.json ({len(policy.config.tasks)})"

    case("digest removed, opted out", "`from_pretrained(path, allow_missing_fingerprint=True)`", opted_out)


# ----- 3. a stuck inference ------------------------------------------------------------------------------


class StuckPolicy(CTVAMPolicy):
    release = threading.Event()

    def predict_action_chunk(self, batch, **kwargs):
        self.release.wait()
        return super().predict_action_chunk(batch, **kwargs)


STUCK_CHILD = """
import signal, sys, threading
sys.path.insert(0, {examples!r})
from fault_cases import StuckPolicy, preprocessed, tiny_config
from lerobot_ctvam.runtime.async_queue import AsyncChunkQueue
queue = AsyncChunkQueue(StuckPolicy(tiny_config()), mode="fci", overlap=4)
if sys.argv[1] == "close_then_exit":
    def on_sigint(signum, frame):
        queue.close(timeout=0.5)
        sys.exit(3)
    signal.signal(signal.SIGINT, on_sigint)
print("waiting", flush=True)
if sys.argv[1] == "with_block":
    with queue:
        queue.select_action(preprocessed())
else:
    queue.select_action(preprocessed())
"""


def preprocessed(batch_size: int = 1) -> dict:
    """A batch as the preprocessor makes it (normalised images, task ids)."""
    obs = {key: torch.randn(batch_size, 3, IMAGE, IMAGE) for key in CAMERAS}
    return {**obs, OBS_STATE: torch.randn(batch_size, STATE_DIM), "observation.task_id": torch.zeros(batch_size, dtype=torch.long)}


def hang_cases() -> None:
    def close_from_thread() -> str:
        queue = AsyncChunkQueue(StuckPolicy(tiny_config()), mode="fci", overlap=4)
        raised = []
        thread = threading.Thread(target=lambda: _catch(raised, queue.select_action, preprocessed()), daemon=True)
        thread.start()
        time.sleep(0.3)
        start = time.perf_counter()
        queue.close(timeout=0.2)
        took = time.perf_counter() - start
        thread.join(5)
        return f"documented behaviour: close returned after {took:.2f} s; the waiting select_action raised \"{raised[0]}\""

    case("close(timeout=0.2) from another thread", "while select_action waits for a stuck inference", close_from_thread)

    def closed_by_handler() -> str:
        queue = AsyncChunkQueue(StuckPolicy(tiny_config()), mode="fci", overlap=4)
        previous = signal.signal(signal.SIGALRM, lambda signum, frame: queue.close(timeout=0.1))
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        try:
            queue.select_action(preprocessed())
            return "returned an action after close()"
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)

    case("close() in a signal handler", "a handler (returning normally) closes the queue during select_action", closed_by_handler)

    for how, given in (
        ("with_block", "SIGINT while `with AsyncChunkQueue(...)` waits in select_action"),
        ("close_then_exit", "SIGINT handler: `close(timeout=0.5)` then `sys.exit(3)`"),
    ):
        def run(how=how) -> str:
            child = subprocess.Popen(
                [sys.executable, "-c", STUCK_CHILD.format(examples=str(Path(__file__).parent)), how],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
            )  # fmt: skip
            assert child.stdout.readline().strip() == "waiting"
            time.sleep(0.5)
            child.send_signal(signal.SIGINT)
            start = time.perf_counter()
            try:
                code = child.wait(timeout=60)
            except subprocess.TimeoutExpired:
                child.kill()
                return "still alive 60 s after SIGINT (killed)"
            return f"documented behaviour: exited {time.perf_counter() - start:.1f} s after SIGINT (status {code})"

        case("process with a stuck inference", given, run)


def _catch(into: list, fn, *args) -> None:
    try:
        fn(*args)
    except RuntimeError as error:
        into.append(error)


# ----- 4 and 5. bad input, silent cases ------------------------------------------------------------------


def input_cases(policy: CTVAMPolicy, pre) -> None:
    def act(obs) -> str:
        policy.reset()
        return f"an action of shape {tuple(policy.select_action(pre(obs)).shape)}"

    case("state of another size", "a 7-value `observation.state` (trained on 6)", lambda: act(observation(state=torch.randn(1, 7))))
    case("numpy state", "`observation.state` as a numpy array", lambda: act(observation(state=np.zeros((1, STATE_DIM), np.float32))))
    case("empty batch", "a batch of 0", lambda: act(observation(batch_size=0)))

    def mixed() -> str:
        batch = preprocessed(2)
        batch[CAMERAS[1]] = torch.randn(3, 3, IMAGE, IMAGE)
        policy.reset()
        return f"an action of shape {tuple(policy.select_action(batch).shape)}"

    case("keys of different batch sizes", "wrist camera batch 3, the rest batch 2", mixed)

    def load(edit: Callable[[Path], None], name: str) -> Callable[[], str]:
        def run() -> str:
            path = fresh_checkpoint(name)
            edit(path)
            CTVAMPolicy.from_pretrained(path)
            return "loaded"

        return run

    def truncate(path: Path, file: str) -> None:
        (path / file).write_text((path / file).read_text()[:-20]) if file.endswith(".json") else (
            (path / file).write_bytes((path / file).read_bytes()[:100])
        )

    case("invalid JSON config", "config.json cut short", load(lambda p: truncate(p, "config.json"), "bad_json"))

    def other_type(path: Path) -> None:
        config = json.loads((path / "config.json").read_text())
        (path / "config.json").write_text(json.dumps({**config, "type": "act"}))

    case("another policy's type", "`\"type\": \"act\"` in config.json", load(other_type, "act_type"))
    case("missing local path", "`CTVAMPolicy.from_pretrained('outputs/train/x/checkpoints/last/pretrained_model')`",
         lambda: CTVAMPolicy.from_pretrained("outputs/train/x/checkpoints/last/pretrained_model") and "loaded")  # fmt: skip
    stats = "policy_preprocessor_step_5_normalizer_processor.safetensors"
    case("truncated statistics", f"{stats} cut to 100 bytes", load(lambda p: truncate(p, stats), "truncated"))

    @contextlib.contextmanager
    def policy_log():
        """The policy's log messages while the block runs."""
        seen = []
        handler = logging.Handler()
        handler.emit = lambda record: seen.append(record.getMessage())
        logger = logging.getLogger("lerobot_ctvam.modeling_ctvam")
        logger.addHandler(handler)
        try:
            yield seen
        finally:
            logger.removeHandler(handler)

    def far_state() -> str:
        with policy_log() as seen:
            policy.reset()
            state = torch.randn(1, STATE_DIM)
            for _ in range(10):
                policy.select_action(pre(observation(state=state * 1000)))
        return f"documented behaviour: {len(seen)} warning in 10 steps: \"{first_line(seen[0])[:110]}...\""

    case("state 1000x off", "the state times 1000, 10 steps", far_state)

    def batch_change() -> str:
        with policy_log() as seen:
            policy.reset()
            policy.select_action(pre(observation(1)))
            shape = tuple(policy.select_action(pre(observation(2))).shape)
        return f"documented behaviour: an action of shape {shape}, warning \"{first_line(seen[0])[:80]}...\""

    case("batch size changes without reset()", "batch 1, then batch 2", batch_change)


def sim_cases() -> None:
    from lerobot.robots.utils import make_robot_from_config

    from lerobot_ctvam.envs.config_fetch_sim import FetchSimConfig
    from lerobot_ctvam.envs.fetch import FetchEnv
    from lerobot_ctvam.envs.fetch_sim import ROBOT_ACTION_NAMES

    env = FetchEnv("push", IMAGE, IMAGE, IMAGE, IMAGE)
    case("FetchEnv step before reset", "`env.step(zeros)` on a new env", lambda: env.step(np.zeros(4)) and "stepped")

    def nan_action() -> str:
        env.reset(seed=0)
        before = env.sim_state().grip_pos
        env.step(np.array([np.nan, 0, 0, 0]))
        return f"stepped; the gripper moved {np.linalg.norm(env.sim_state().grip_pos - before):.2f} m"

    case("NaN action", "`env.step([nan, 0, 0, 0])`", nan_action)
    env.close()
    case("FetchEnv step after close", "`env.step(zeros)` after `env.close()`", lambda: env.step(np.zeros(4)) and "stepped")

    robot = make_robot_from_config(FetchSimConfig(image_size=IMAGE, calibration_dir=WORKDIR / "calibration"))
    robot.connect()
    command = dict.fromkeys(ROBOT_ACTION_NAMES, 0.0)
    try:
        case("fetch_sim +inf command", "`send_action({'x.vel': inf, ...})`",
             lambda: f"sent {robot.send_action({**command, 'x.vel': float('inf')})}")  # fmt: skip
        case("fetch_sim non-numeric command", "`send_action({'y.vel': 'fast', ...})`",
             lambda: f"sent {robot.send_action({**command, 'y.vel': 'fast'})}")  # fmt: skip
    finally:
        robot.disconnect()


def main() -> None:
    global WORKDIR
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=None, help="where the cases write (default: a temporary folder)")
    args = parser.parse_args()
    WORKDIR = (args.workdir or Path(tempfile.mkdtemp(prefix="ctvam-faults-"))).resolve()
    WORKDIR.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(1)
    try:
        policy, _ = make_checkpoint()
        pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(WORKDIR / "checkpoint"))
        recorder_cases()
        checkpoint_cases()
        hang_cases()
        input_cases(policy, pre)
        sim_cases()
    finally:
        StuckPolicy.release.set()
        if args.workdir is None:
            shutil.rmtree(WORKDIR, ignore_errors=True)
    print("| case | input | observed |\n|---|---|---|")
    for row in ROWS:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
