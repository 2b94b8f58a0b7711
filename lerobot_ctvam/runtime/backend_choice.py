"""`--policy.inference_backend=auto`: the CPU backend measured fastest for this checkpoint on this CPU.

The candidates are what this CPU and this install can run: eager torch (fp32) always; OpenVINO fp32 where
OpenVINO is installed; OpenVINO bf16 where OpenVINO reports bf16 units (AVX512-BF16 or AMX) and its chunk
stays within `BF16_TOLERANCE` of the fp32 chunk on the same noise (and it is chosen only where it is
clearly faster than fp32: `BF16_MIN_SPEEDUP`). Each samples the same chunks (batch 1)
after a warm-up that converts its graphs (kept in OpenVINO's graph cache, so a later load of the same
weights skips the conversion); the fastest median wins. The choice, every candidate's figure and why a
candidate was left out go to the log.

int8 is not a candidate: its actions differ from fp32 by more than a parity bound can vouch for, so it
would need a success check on the task itself, which a policy cannot run at load.
"""

import logging
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

logger = logging.getLogger(__name__)

# Largest |bf16 chunk - fp32 chunk| (normalised actions, same noise) for bf16 to be chosen: about what
# bf16's 8-bit mantissa leaves after a chunk's Euler steps (tests/test_openvino.py bounds the same).
BF16_TOLERANCE = 5e-2
# bf16 changes the actions, so it must beat the fastest fp32 backend by this factor: where they are close
# (the small preset: 36 against 39 ms on a Zen 5 EPYC) timing noise would pick fp32 in one process and bf16
# in the next.
BF16_MIN_SPEEDUP = 1.1


@dataclass(frozen=True)
class Measured:
    backend: str
    median_ms: float
    max_abs_diff: float  # against eager torch fp32 on the same noise (0 for torch itself)


def candidates(capabilities: list[str] | None, device: str, autocast_bf16: bool) -> tuple[list[str], list[str]]:
    """The backends worth measuring and, for each left out, why.

    capabilities: OpenVINO's CPU ``OPTIMIZATION_CAPABILITIES`` (e.g. ["FP32", "BF16", "INT8"]), None where
    OpenVINO is not installed."""
    if device != "cpu":
        return ["torch"], [f"OpenVINO runs on the CPU, the policy on {device}"]
    if autocast_bf16:
        return ["torch"], ["inference_autocast_bf16 is torch's autocast"]
    if capabilities is None:
        return ["torch"], ["OpenVINO is not installed (pip install 'lerobot_policy_ctvam[openvino]')"]
    chosen, left_out = ["torch", "openvino"], []
    if "BF16" in capabilities:
        chosen.append("openvino_bf16")
    else:
        left_out.append(f"openvino_bf16: no bf16 units (OpenVINO's CPU capabilities: {', '.join(capabilities)})")
    return chosen, left_out


def choose(measured: list[Measured]) -> tuple[str, str]:
    """The fastest fp32 backend, or bf16 where its chunk stays within its parity bound and it is at least
    BF16_MIN_SPEEDUP x faster; and the line that says why."""
    fp32 = min((m for m in measured if m.backend != "openvino_bf16"), key=lambda m: m.median_ms)
    bf16 = next((m for m in measured if m.backend == "openvino_bf16"), None)
    notes = {}
    if bf16 is not None and bf16.max_abs_diff > BF16_TOLERANCE:
        notes[bf16] = f" beyond the bf16 bound {BF16_TOLERANCE:g}"
    elif bf16 is not None and bf16.median_ms * BF16_MIN_SPEEDUP > fp32.median_ms:
        notes[bf16] = f" under {BF16_MIN_SPEEDUP:g}x the fastest fp32"
    best = fp32 if bf16 is None or bf16 in notes else bf16
    figures = ", ".join(
        f"{m.backend} {m.median_ms:.1f} ms" + (f" (max |diff| {m.max_abs_diff:.1e})" if m.backend != "torch" else "")
        + notes.get(m, "")
        for m in measured
    )
    return best.backend, f"{best.backend}, the fastest per chunk at batch 1: {figures}"


def measure(sample: Callable[[str], Tensor], backends: list[str], repeats: int = 5) -> list[Measured]:
    """Time ``sample(backend)`` (one chunk, the same noise every call) for each backend, torch first."""
    reference = None
    measured = []
    for backend in backends:
        chunk = sample(backend)  # warm-up: converts and compiles an OpenVINO backend's graphs
        reference = chunk if reference is None else reference
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            sample(backend)
            seconds.append(time.perf_counter() - start)
        diff = float((chunk - reference).abs().max())
        measured.append(Measured(backend, 1000 * statistics.median(seconds), diff))
    return measured
