"""ctvam-record under faults: a crash or a SIGTERM leaves the saved episodes a readable dataset, and
--resume=true records the rest from where each task stopped (the episodes of an uninterrupted run)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import draccus
import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_ctvam.envs import record as record_module
from lerobot_ctvam.envs.record import RecordConfig, record

SIZE = 32
REPO = "local/fetch_mt"
KEYS = (OBS_STATE, ACTION, "episode_index", "frame_index", "index", "task_index")


def make_config(root: Path, *args: str) -> RecordConfig:
    return draccus.parse(
        RecordConfig, args=["--env.type=fetch", f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}",
                            f"--root={root}", *args],
    )  # fmt: skip


def columns(root: Path) -> dict[str, np.ndarray]:
    dataset = LeRobotDataset(REPO, root=root)
    table = dataset.hf_dataset.with_format("numpy")
    return {key: np.stack(table[key]) for key in KEYS}


def assert_same_episodes(first: Path, second: Path) -> None:
    a, b = columns(first), columns(second)
    for key in KEYS:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    da, db = LeRobotDataset(REPO, root=first), LeRobotDataset(REPO, root=second)
    assert da.meta.tasks.equals(db.meta.tasks)
    for i in (0, len(da) - 1):
        np.testing.assert_array_equal(da[i]["observation.images.gripper"].numpy(), db[i]["observation.images.gripper"].numpy())


ARGS = ("--tasks=reach,push", "--episodes_per_task=2", "--seed=3")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("reference") / "fetch_mt"
    record(make_config(root, *ARGS))
    return root


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_a_crash_between_episodes_keeps_them_and_resume_records_the_rest(reference, tmp_path, monkeypatch):
    root = tmp_path / "crashed"
    run = record_module.run_expert_episode
    calls = []

    def crash_on_the_fourth(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise RuntimeError("the simulator crashed on purpose")
        return run(*args, **kwargs)

    monkeypatch.setattr(record_module, "run_expert_episode", crash_on_the_fourth)
    with pytest.raises(RuntimeError, match="on purpose"):
        record(make_config(root, *ARGS))
    saved = LeRobotDataset(REPO, root=root)  # readable: the writer was finalised
    assert 1 <= saved.meta.total_episodes <= 3 and len(saved) == saved.meta.total_frames
    assert json.loads((root / record_module.PROGRESS_FILE).read_text())["tasks"]["reach"]["kept"] >= 1
    with pytest.raises(draccus.utils.ParsingError):  # a plain re-run still refuses the directory
        make_config(root, *ARGS)

    monkeypatch.setattr(record_module, "run_expert_episode", run)
    record(make_config(root, *ARGS, "--resume=true"))
    assert_same_episodes(reference, root)
    record(make_config(root, *ARGS, "--resume=true"))  # nothing left to record: unchanged
    assert_same_episodes(reference, root)


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_resume_refuses_other_settings_or_no_dataset(reference, tmp_path):
    with pytest.raises(record_module.RecordError, match=r"other settings \(seed: recorded 3, now 4\)"):
        record(make_config(reference, "--tasks=reach,push", "--episodes_per_task=2", "--seed=4", "--resume=true"))
    with pytest.raises(record_module.RecordError, match="holds no dataset to resume"):
        record(make_config(tmp_path / "empty", *ARGS, "--resume=true"))
    with pytest.raises(draccus.utils.ParsingError):
        make_config(reference, *ARGS, "--resume=true", "--overwrite=true")


def wait_for_episodes(info: Path, at_least: int, child: subprocess.Popen, timeout_s: float = 240) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert child.poll() is None, child.communicate()[1][-3000:]
        try:
            if json.loads(info.read_text())["total_episodes"] >= at_least:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"{info} never reached {at_least} episodes")


def ctvam_record(*args: str) -> subprocess.Popen:
    cli = str(Path(sys.executable).with_name("ctvam-record"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [cli, "--env.type=fetch", f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}", *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


PUSH = ("--tasks=push", "--episodes_per_task=6", "--seed=0")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigterm_leaves_a_readable_dataset_and_resume_completes_it(tmp_path):
    root = tmp_path / "killed"
    child = ctvam_record(f"--root={root}", *PUSH)
    try:
        wait_for_episodes(root / "meta" / "info.json", 2, child)
        child.send_signal(signal.SIGTERM)
        _, stderr = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
    saved = LeRobotDataset(REPO, root=root)  # before: ArrowInvalid, Parquet magic bytes not found
    assert 2 <= saved.meta.total_episodes < 6 and len(saved) == saved.meta.total_frames
    assert child.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    assert "stopped by SIGTERM" in stderr and "--resume=true" in stderr and "Traceback" not in stderr
    assert f"the {saved.meta.total_episodes} episodes saved so far" in stderr

    record(make_config(root, *PUSH, "--resume=true"))
    reference = tmp_path / "reference"
    record(make_config(reference, *PUSH))
    assert_same_episodes(reference, root)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_sigterm_to_a_parallel_recording_merges_what_the_workers_saved(tmp_path):
    root = tmp_path / "parallel"
    args = ("--tasks=reach,push", "--episodes_per_task=6", "--seed=0")
    child = ctvam_record(f"--root={root}", *args, "--num_workers=2")
    try:
        deadline = time.monotonic() + 400
        while not any(json.loads(p.read_text()).get("total_episodes", 0) >= 1
                      for p in tmp_path.glob(".parallel-shards-*/*/meta/info.json") if p.stat().st_size):  # fmt: skip
            assert child.poll() is None and time.monotonic() < deadline, child.communicate()[1][-3000:]
            time.sleep(0.1)
        child.send_signal(signal.SIGTERM)
        _, stderr = child.communicate(timeout=300)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    saved = LeRobotDataset(REPO, root=root)
    assert 1 <= saved.meta.total_episodes < 12
    assert not list(tmp_path.glob(".parallel-shards-*"))

    record(make_config(root, *args, "--resume=true"))
    reference = tmp_path / "reference"
    record(make_config(reference, *args))
    # Resumed, each task's episodes follow its first ones: the same episodes per task, in another order.
    a, b = columns(reference), columns(root)
    for task in (0, 1):
        ea, eb = a["task_index"] == task, b["task_index"] == task
        for key in (OBS_STATE, ACTION, "frame_index"):
            np.testing.assert_array_equal(a[key][ea], b[key][eb], err_msg=f"task {task} {key}")
