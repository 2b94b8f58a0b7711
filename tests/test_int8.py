"""int8: OpenVINO graphs with NNCF's int8 weights, the success check that lets `auto` take them, and its record."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig

from conftest import tiny_batch, tiny_config, write_fetch_checkpoint
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime import backend_choice, int8_success, openvino_backend
from lerobot_ctvam.runtime.backend_choice import INT8_TOLERANCE
from lerobot_ctvam.runtime.int8_success import CHECK_FILE, judge, verdict
from lerobot_ctvam.runtime.openvino_backend import OpenVINOCTVAM
from lerobot_ctvam.sampling.flow import uniform_noise

H, D = 8, 4  # the tiny config's chunk and action dims


def model_and_observation():
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config()).eval()
    batch = {k: v for k, v in tiny_batch(policy.config, batch_size=1, seed=3).items() if k not in ("action", "action_is_pad")}
    return policy.model, policy._observation(policy._remember(batch))


def sampled(model, obs, noise, runtime=None) -> torch.Tensor:
    with torch.no_grad():
        return model.sample(obs, noise=noise.clone(), runtime=runtime)


@pytest.mark.slow  # OpenVINO conversions
def test_int8_chunk_is_within_its_bound_of_eager_and_its_graphs_are_kept(tmp_path, monkeypatch):
    """Its weights really are int8 (the chunk differs from OpenVINO fp32's), it stays within the bound `auto`
    holds it to, and a later process compiles the kept int8 graphs without NNCF."""
    pytest.importorskip("nncf")
    model, obs = model_and_observation()
    noise = uniform_noise((1, H, D))
    eager, fp32 = sampled(model, obs, noise), sampled(model, obs, noise, OpenVINOCTVAM(model, "f32", tmp_path))
    int8 = sampled(model, obs, noise, OpenVINOCTVAM(model, "int8", tmp_path))
    assert (int8 - eager).abs().max() <= INT8_TOLERANCE
    assert (int8 - fp32).abs().max() > 1e-5 >= (fp32 - eager).abs().max()
    assert len(list(tmp_path.rglob("*-int8.xml"))) == 2  # the encoder and a velocity step, beside the fp32 ones

    def no_nncf(graph):
        raise AssertionError("int8 weights compressed again")

    monkeypatch.setattr(openvino_backend, "compress_to_int8", no_nncf)
    assert torch.equal(sampled(model, obs, noise, OpenVINOCTVAM(model, "int8", tmp_path)), int8)


def test_int8_passes_only_inside_fp32_s_interval_on_every_task():
    # fp32 32/50: Wilson interval [50.1, 75.9]
    passed, why = judge({"push": {"fp32": [32, 50], "int8": [30, 50]}, "reach": {"fp32": [48, 50], "int8": [48, 50]}})
    assert passed and "push 60.0% (30/50) inside fp32's 64.0% [50.1, 75.9] (32/50)" in why
    passed, why = judge({"push": {"fp32": [32, 50], "int8": [20, 50]}, "reach": {"fp32": [48, 50], "int8": [48, 50]}})
    assert not passed and "push 40.0% (20/50) outside" in why and "reach 96.0% (48/50) inside" in why


def test_the_verdict_says_why_int8_is_or_is_not_taken():
    model, _ = model_and_observation()
    tasks = {"push": {"fp32": [32, 50], "int8": [31, 50]}}
    ok, why = verdict(None, model)
    assert not ok and "no int8 success check" in why
    ok, why = verdict(int8_success.record(model, tasks), model)
    assert ok and why.startswith("int8 passed its success check: push 62.0%")
    ok, why = verdict(int8_success.record(model, {"push": {"fp32": [32, 50], "int8": [10, 50]}}), model)
    assert not ok and why.startswith("int8 failed its success check")
    other = int8_success.record(model, tasks)
    with torch.no_grad():
        model.head.bias.add_(0.5)  # fine-tuned since the check
    ok, why = verdict(other, model)
    assert not ok and "checked other weights" in why


def test_a_record_that_is_not_one_is_refused_by_name(tmp_path):
    assert int8_success.read(tmp_path) is None
    (tmp_path / CHECK_FILE).write_text('{"passed": true}')
    with pytest.raises(ValueError, match=rf"{CHECK_FILE} is not an int8 success check \(KeyError"):
        int8_success.read(tmp_path)


@pytest.mark.slow  # two lerobot-eval runs and OpenVINO conversions
def test_the_check_command_writes_the_record_that_auto_reads(tmp_path, monkeypatch, caplog):
    """`ctvam-bench int8-check` as a user runs it; then `auto` at load, on this CPU with the flags of a CPU with
    VNNI and of one without, with the record, without it and with one of other weights."""
    pytest.importorskip("nncf")
    checkpoint = write_fetch_checkpoint(tmp_path / "ckpt", image=96)
    cmd = [str(Path(sys.executable).with_name("ctvam-bench")), "int8-check", f"--policy.path={checkpoint}",
           "--tasks=reach", "--n_episodes=1", f"--output_dir={tmp_path / 'bench'}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    record = json.loads((checkpoint / CHECK_FILE).read_text())
    assert record["tasks"]["reach"]["fp32"][1] == record["tasks"]["reach"]["int8"][1] == 1
    assert record["passed"] == judge(record["tasks"])[0]
    assert "| reach |" in (tmp_path / "bench" / "int8-check" / "table.md").read_text()

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.inference_backend = "auto"

    def auto_line(flags: frozenset[str]) -> str:
        monkeypatch.setattr(backend_choice, "cpu_flags", lambda: flags)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="lerobot_ctvam.modeling_ctvam"):
            CTVAMPolicy.from_pretrained(checkpoint, config=config)
        return next(r.getMessage() for r in caplog.records if "inference backend (auto)" in r.getMessage())

    vnni = frozenset({"avx512f", "avx512_vnni"})
    line = auto_line(vnni)
    if record["passed"]:
        assert "openvino_int8 " in line and "int8 passed its success check: reach" in line
    else:
        assert "not measured: openvino_int8: int8 failed its success check" in line
    assert "not measured: openvino_int8: no int8 units (VNNI or AMX)" in auto_line(frozenset({"avx2", "fma"}))
    monkeypatch.setattr(backend_choice, "nncf_installed", lambda: False)
    assert "not measured: openvino_int8: NNCF is not installed" in auto_line(vnni)
    monkeypatch.setattr(backend_choice, "nncf_installed", lambda: True)
    (checkpoint / CHECK_FILE).write_text(json.dumps({**record, "weights": "0" * 64}))
    assert "not measured: openvino_int8: its openvino_int8_check.json checked other weights" in auto_line(vnni)
    (checkpoint / CHECK_FILE).unlink()
    assert "not measured: openvino_int8: no int8 success check with this checkpoint" in auto_line(vnni)
