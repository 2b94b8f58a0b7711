"""inference_backend='auto' (the default): the backend measured fastest on this CPU, chosen at load and logged."""

import logging
import re
from types import SimpleNamespace

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig

from conftest import tiny_batch, tiny_config
from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime import backend_choice
from lerobot_ctvam.runtime.backend_choice import BF16_TOLERANCE, INT8_TOLERANCE, Measured, candidates, choose
from lerobot_ctvam.runtime.openvino_backend import cpu_capabilities
from lerobot_ctvam.sampling.flow import uniform_noise

# OpenVINO's CPU capabilities on the CPUs these machines have had (simulated here on any CPU).
AVX2 = ["WINOGRAD", "FP32", "INT8", "BIN", "EXPORT_IMPORT"]
AVX512_BF16 = ["BF16", "WINOGRAD", "FP32", "INT8", "BIN", "EXPORT_IMPORT"]


def test_auto_is_the_default():
    assert CTVAMConfig.__dataclass_fields__["inference_backend"].default == "auto"
    tiny_config(inference_backend="auto", device="cuda")  # on an accelerator auto means torch, not an error


@pytest.mark.parametrize(
    ("capabilities", "device", "autocast", "measured", "reason"),
    [
        (None, "cpu", False, ["torch"], "OpenVINO is not installed"),
        (AVX2, "cpu", False, ["torch", "openvino"], "openvino_bf16: no bf16 units"),
        (AVX512_BF16, "cpu", False, ["torch", "openvino", "openvino_bf16"], None),
        (AVX512_BF16, "cuda", False, ["torch"], "the policy on cuda"),
        (AVX512_BF16, "cpu", True, ["torch"], "torch's autocast"),
    ],
)
def test_candidates_follow_the_cpu_capabilities(capabilities, device, autocast, measured, reason):
    backends, left_out = candidates(capabilities, device, autocast, VNNI, PASSED)
    assert backends == [*measured, *(["openvino_int8"] if len(measured) > 1 else [])]
    assert (reason is None and not left_out) or any(reason in line for line in left_out)


VNNI, AVX2_FLAGS = frozenset({"avx512f", "avx512_vnni"}), frozenset({"avx2", "fma"})
PASSED = (True, "int8 passed its success check: push 62.0% (31/50) inside fp32's ...")


@pytest.mark.parametrize(
    ("flags", "check", "reason"),
    [
        (AVX2_FLAGS, PASSED, "openvino_int8: no int8 units (VNNI or AMX)"),
        (frozenset({"amx_int8"}), None, "openvino_int8: no int8 success check"),
        (frozenset({"avx_vnni"}), (False, "int8 failed its success check: push 20.0% ..."), "openvino_int8: int8 failed its success check"),
    ],
)
def test_int8_is_a_candidate_only_with_int8_units_and_a_passing_success_check(flags, check, reason):
    backends, left_out = candidates(AVX512_BF16, "cpu", False, flags, check)
    assert backends == ["torch", "openvino", "openvino_bf16"]
    assert any(line.startswith(reason) for line in left_out)


def test_the_fastest_within_its_parity_bound_is_chosen_and_the_reason_names_every_figure():
    measured = [Measured("torch", 30.0, 0.0), Measured("openvino", 20.0, 2e-7), Measured("openvino_bf16", 12.0, 3e-3)]
    backend, why = choose(measured)
    assert backend == "openvino_bf16"
    assert "torch 30.0 ms" in why and "openvino 20.0 ms (max |diff| 2.0e-07)" in why and "openvino_bf16 12.0 ms" in why
    # bf16 beyond its bound is not chosen however fast; the log says why.
    off = [*measured[:2], Measured("openvino_bf16", 12.0, 2 * BF16_TOLERANCE)]
    backend, why = choose(off)
    assert backend == "openvino" and "beyond the bf16 bound" in why
    assert choose([Measured("torch", 30.0, 0.0), Measured("openvino", 31.0, 1e-7)])[0] == "torch"
    # bf16 changes the actions: a few percent faster, as timing noise can make it, does not buy it.
    close = [*measured[:2], Measured("openvino_bf16", 19.0, 3e-3)]
    backend, why = choose(close)
    assert backend == "openvino" and "openvino_bf16 19.0 ms (max |diff| 3.0e-03) under 1.1x the fastest fp32" in why


def test_int8_is_chosen_where_fastest_within_its_bound():
    measured = [Measured("torch", 30.0, 0.0), Measured("openvino", 20.0, 2e-7), Measured("openvino_bf16", 12.0, 3e-3)]
    assert choose([*measured, Measured("openvino_int8", 10.0, 1e-2)])[0] == "openvino_int8"
    assert choose([*measured, Measured("openvino_int8", 13.0, 1e-2)])[0] == "openvino_bf16"
    backend, why = choose([*measured[:2], Measured("openvino_int8", 10.0, 2 * INT8_TOLERANCE)])
    assert backend == "openvino" and "beyond the int8 bound" in why


def timed(monkeypatch, chunk_ms: dict[str, float]):
    """A sample function whose chunks take chunk_ms[backend] on a fake clock, and the backends it ran, in order."""
    clock, ran = [0.0], []
    monkeypatch.setattr(backend_choice, "time", SimpleNamespace(perf_counter=lambda: clock[0]))

    def sample(backend):
        ran.append(backend)
        clock[0] += chunk_ms[backend] / 1000
        return torch.zeros(1, 8, 4)

    return sample, ran


def test_torch_is_timed_last_and_stops_early_where_clearly_slower_than_openvino(monkeypatch):
    sample, ran = timed(monkeypatch, {"torch": 520.0, "openvino": 330.0, "openvino_bf16": 224.0})
    measured = backend_choice.measure(sample, ["torch", "openvino", "openvino_bf16"])
    assert [m.backend for m in measured] == ["torch", "openvino", "openvino_bf16"]  # the log's order
    assert [m.median_ms for m in measured] == pytest.approx([520.0, 330.0, 224.0])
    # torch's warm-up first (the parity reference), then each backend's warm-up and timed chunks, torch's last:
    # 520 ms > 1.5 x 330 ms, so torch stops after two timed chunks; bf16 is always timed in full.
    assert ran == ["torch", *["openvino"] * 6, *["openvino_bf16"] * 6, "torch", "torch"]


def test_every_chunk_is_timed_where_the_fp32_backends_are_close(monkeypatch):
    sample, ran = timed(monkeypatch, {"torch": 400.0, "openvino": 330.0})
    measured = backend_choice.measure(sample, ["torch", "openvino"])
    assert ran.count("torch") == 6 and ran.count("openvino") == 6
    assert choose(measured)[0] == "openvino"


def test_a_policy_in_training_samples_in_torch_without_measuring(monkeypatch):
    """Its weights change between evaluations: measuring (and converting graphs) is for a loaded checkpoint."""
    monkeypatch.setattr(backend_choice, "measure", lambda *a, **k: pytest.fail("measured in training"))
    policy = CTVAMPolicy(tiny_config(inference_backend="auto")).eval()
    obs = {k: v for k, v in tiny_batch(policy.config, batch_size=1).items() if k not in ("action", "action_is_pad")}
    policy.predict_action_chunk(obs)
    assert policy._runtime() is None and policy._chosen_backend is None


def test_without_openvino_auto_is_torch_without_measuring(monkeypatch, caplog):
    monkeypatch.setattr("lerobot_ctvam.modeling_ctvam.cpu_capabilities", lambda: None)
    monkeypatch.setattr(backend_choice, "measure", lambda *a, **k: pytest.fail("nothing to measure"))
    policy = CTVAMPolicy(tiny_config(inference_backend="auto")).eval()
    with caplog.at_level(logging.INFO, logger="lerobot_ctvam.modeling_ctvam"):
        policy.prepare_backend()
    assert policy._chosen_backend == "torch"
    assert "inference backend (auto): torch (OpenVINO is not installed" in caplog.text


@pytest.mark.slow  # OpenVINO conversions
@pytest.mark.parametrize("capabilities", [AVX2, AVX512_BF16], ids=["avx2", "avx512_bf16"])
def test_a_loaded_checkpoint_runs_the_backend_measured_fastest(tmp_path, monkeypatch, caplog, capabilities):
    """On this CPU, with the capability flags of another: the choice is one of the candidates, logged with
    every figure, and the chunk it samples matches eager torch within the chosen backend's bound."""
    pytest.importorskip("openvino")
    if "BF16" in capabilities and "BF16" not in cpu_capabilities():
        pytest.skip("this CPU has no bf16 units: OpenVINO would refuse to compile in bf16")
    monkeypatch.setattr("lerobot_ctvam.modeling_ctvam.cpu_capabilities", lambda: capabilities)
    torch.manual_seed(0)
    CTVAMPolicy(tiny_config(inference_backend="auto")).save_pretrained(tmp_path)
    with caplog.at_level(logging.INFO, logger="lerobot_ctvam"):  # the choice, and the backend's compilations
        policy = CTVAMPolicy.from_pretrained(tmp_path)
    chosen = policy._chosen_backend
    backends, _ = candidates(capabilities, "cpu", False)
    assert chosen in backends  # measured at load, not in the first control period
    messages = [r.getMessage() for r in caplog.records]
    chose_at = next(i for i, m in enumerate(messages) if "inference backend (auto)" in m)
    line = messages[chose_at]
    assert all(re.search(rf"{b} [0-9.]+ ms", line) for b in backends)
    # The chosen backend keeps the graphs its measurement compiled: none is compiled again after the choice.
    assert not [m for m in messages[chose_at:] if m.startswith("CT-VAM: encoder")]
    assert ("not measured: openvino_bf16: no bf16 units" in line) == ("BF16" not in capabilities)

    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.inference_backend = "torch"
    eager = CTVAMPolicy.from_pretrained(tmp_path, config=config)
    obs = {k: v for k, v in tiny_batch(config, batch_size=1, seed=3).items() if k not in ("action", "action_is_pad")}
    noise = uniform_noise((1, config.chunk_size, eager.action_dim))
    chunks = [p.predict_action_chunk(obs, noise=noise.clone()) for p in (policy, eager)]
    bound = BF16_TOLERANCE if chosen == "openvino_bf16" else 1e-5
    assert (chunks[0] - chunks[1]).abs().max() <= bound
