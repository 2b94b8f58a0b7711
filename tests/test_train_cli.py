"""`lerobot-train --policy.type=ctvam` end to end, offline: train, checkpoint, resume, load, act."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_STATE

from conftest import PRIMARY, TINY, WRIST
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

pytestmark = pytest.mark.slow  # lerobot-train end to end

LEROBOT_TRAIN = str(Path(sys.executable).with_name("lerobot-train"))
# conftest.TINY as CLI flags (device stays LeRobot's choice, which is the CPU here)
TINY_FLAGS = [
    f"--policy.{k}=" + (f"[{','.join(map(str, v))}]" if isinstance(v, list) else str(v))
    for k, v in TINY.items()
    if k != "device"
]


def run(args, cwd, env=None):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **(env or {})}
    proc = subprocess.run([LEROBOT_TRAIN, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return proc.stdout + proc.stderr


def test_lerobot_train_checkpoint_resume_and_act(tiny_dataset, tmp_path):
    out = tmp_path / "train"
    log = run(
        [
            "--policy.type=ctvam",
            *TINY_FLAGS,
            "--policy.push_to_hub=false",
            "--policy.discover_packages_path=lerobot_ctvam",
            "--dataset.repo_id=local/tiny",
            f"--dataset.root={tiny_dataset}",
            f"--output_dir={out}",
            "--steps=4",
            "--save_freq=2",
            "--log_freq=2",
            "--batch_size=4",
            "--num_workers=0",
            "--trackio.enable=false",
        ],
        cwd=tmp_path,
    )
    assert "gate_aq:" in log and "gate_dense:" in log and "loss:" in log  # the log shows the gates
    ckpt = out / "checkpoints" / "000004" / "pretrained_model"
    assert json.loads((ckpt / "config.json").read_text())["dim_model"] == TINY["dim_model"]
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "train_config.json"} <= {
        p.name for p in ckpt.iterdir()
    }

    log = run(
        [f"--config_path={out / 'checkpoints' / 'last' / 'pretrained_model' / 'train_config.json'}", "--resume=true", "--steps=6"],
        cwd=tmp_path,
    )
    # It went on from step 4: its first logged step is 6 (log_freq 2), where a fresh run would log 2 and 4 first.
    assert re.findall(r"step:(\d+)", log) == ["6"], re.findall(r"step:\S+", log)
    assert (out / "checkpoints" / "000006").is_dir()
    assert json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())["step"] == 6

    policy = CTVAMPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(out / "checkpoints" / "last" / "pretrained_model"))
    dataset = LeRobotDataset("local/tiny", root=tiny_dataset)
    items = [dataset[i] for i in (0, 20, 40)]
    batch = {k: torch.stack([it[k] for it in items]) for k in (PRIMARY, WRIST, OBS_STATE)}
    batch["task"] = [it["task"] for it in items]
    action = post(policy.select_action(pre(batch)))
    assert action.shape == (3, dataset.meta.features["action"]["shape"][0])
    assert torch.isfinite(action).all()
    shutil.rmtree(out)
