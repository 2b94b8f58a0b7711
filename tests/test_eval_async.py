"""`ctvam-eval-async` end to end on the Fetch suite: every mode, the table, the JSON, the plot, the video."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import write_fetch_checkpoint

pytestmark = pytest.mark.slow  # ctvam-eval-async in the sim

EVAL_ASYNC = str(Path(sys.executable).with_name("ctvam-eval-async"))
IMAGE = 32


@pytest.mark.timeout(240)
def test_eval_async_cli_reports_every_mode(tmp_path):
    checkpoint = write_fetch_checkpoint(tmp_path / "ckpt")
    out = tmp_path / "eval"
    h, k = 8, 3
    proc = subprocess.run(
        [
            EVAL_ASYNC,
            f"--policy.path={checkpoint}",
            "--env.type=fetch",
            "--env.task=reach",
            "--env.episode_length=14",
            f"--env.observation_height={IMAGE}",
            f"--env.observation_width={IMAGE}",
            "--env.visualization_height=64",
            "--env.visualization_width=64",
            "--eval.n_episodes=2",
            "--eval.batch_size=1",
            "--control_period_s=0.01",
            f"--overlap={k}",
            f"--output_dir={out}",
        ],
        env={**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=230,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    assert "| reach | fci |" in proc.stdout and "S-L0 ms" in proc.stdout

    info = json.loads((out / "eval_async_info.json").read_text())
    assert set(info["results"]["reach"]) == {"sync", "async", "hard", "fci", "rtc"}
    for mode, episodes in info["per_episode"]["reach"].items():
        assert len(episodes) == 2
        # Every chunk after the first adds H - K actions (H for sync), so the starts are fixed by the schedule.
        new_per_chunk = h if mode == "sync" else h - k
        for episode in episodes:
            assert episode["inference_calls"] == math.ceil(episode["n_actions"] / new_per_chunk)
            assert len(episode["switch_jumps"]) == math.ceil((episode["n_actions"] - h) / new_per_chunk)
            assert episode["stall_s"] >= episode["cold_start_s"] > 0
        row = info["results"]["reach"][mode]
        assert row["T_s"] == pytest.approx(row["n_actions"] * 0.01 + row["stall_s"])
    assert (out / "actions_reach.png").stat().st_size > 0
    videos = sorted(p.name for p in (out / "videos").iterdir())
    assert len(videos) == 5 and all(v.startswith("reach_") and v.endswith(".mp4") for v in videos)
