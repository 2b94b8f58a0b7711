"""`--policy.inference_backend=auto`: the CPU backend measured fastest for this checkpoint on this CPU.

The candidates are what this CPU and this install can run: eager torch (fp32) always; OpenVINO fp32 where
OpenVINO is installed; OpenVINO bf16 where OpenVINO reports bf16 units (AVX512-BF16 or AMX); OpenVINO int8
where the CPU has int8 units (VNNI or AMX) and the checkpoint carries a passing int8 success check for its
weights (runtime/int8_success.py: int8's actions differ from fp32's by more than a parity bound can vouch
for, so the task decides, and a policy cannot run the task at load). Each samples the same chunks (batch 1)
after a warm-up that converts its graphs (kept in OpenVINO's graph cache, so a later load of the same
weights skips the conversion); the fastest median wins, bf16 and int8 only within their parity bound of the
fp32 chunk on the same noise and where clearly faster than fp32 (`LOW_PRECISION_MIN_SPEEDUP`). The choice,
every candidate's figure and why a candidate was left out go to the log.
"""

import importlib.util
import logging
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torch import Tensor

logger = logging.getLogger(__name__)

# Largest |bf16 chunk - fp32 chunk| (normalised actions, same noise) for bf16 to be chosen: about what
# bf16's 8-bit mantissa leaves after a chunk's Euler steps (tests/test_openvino.py bounds the same).
BF16_TOLERANCE = 5e-2
# The same for int8 weights: the paper preset's chunk moved by 1.2e-2 (docs/benchmarks.md a). The bound
# only catches a broken graph; whether the actions still solve the task is the success check's to say.
INT8_TOLERANCE = 5e-2
TOLERANCES = {"openvino_bf16": ("bf16", BF16_TOLERANCE), "openvino_int8": ("int8", INT8_TOLERANCE)}
# bf16 and int8 change the actions, so they must beat the fastest fp32 backend by this factor: where they
# are close (the small preset: 36 against 39 ms on a Zen 5 EPYC) timing noise would pick fp32 in one process
# and bf16 in the next.
LOW_PRECISION_MIN_SPEEDUP = 1.1
# /proc/cpuinfo's names of the instructions OpenVINO computes int8 matmuls with.
INT8_UNITS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})


@dataclass(frozen=True)
class Measured:
    backend: str
    median_ms: float
    max_abs_diff: float  # against eager torch fp32 on the same noise (0 for torch itself)


def cpu_flags() -> frozenset[str]:
    """The CPU's instruction set flags as Linux names them in /proc/cpuinfo (empty elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    line = next((line for line in text.splitlines() if line.startswith("flags")), "")
    return frozenset(line.partition(":")[2].split())


def nncf_installed() -> bool:
    """Whether NNCF, which compresses the int8 graphs, is installed (found, not imported: that takes seconds)."""
    return importlib.util.find_spec("nncf") is not None


def candidates(
    capabilities: list[str] | None, device: str, autocast_bf16: bool, flags: frozenset[str] = frozenset(),
    int8_check: tuple[bool, str] | None = None,
) -> tuple[list[str], list[str]]:
    """The backends worth measuring and, for each left out, why.

    capabilities: OpenVINO's CPU ``OPTIMIZATION_CAPABILITIES`` (e.g. ["FP32", "BF16", "INT8"]), None where
    OpenVINO is not installed. flags: the CPU's (`cpu_flags`). int8_check: (passed, why) of the checkpoint's
    int8 success check (`int8_success.verdict`), read only where the CPU has int8 units."""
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
    if not INT8_UNITS & flags:
        left_out.append("openvino_int8: no int8 units (VNNI or AMX)")
    elif int8_check is None or not int8_check[0]:
        left_out.append(f"openvino_int8: {int8_check[1] if int8_check else 'no int8 success check'}")
    else:
        chosen.append("openvino_int8")
    return chosen, left_out


def choose(measured: list[Measured]) -> tuple[str, str]:
    """The fastest of: the fastest fp32 backend, and bf16 or int8 where its chunk stays within its parity
    bound and it is at least LOW_PRECISION_MIN_SPEEDUP x faster than that; and the line that says why."""
    fp32 = min((m for m in measured if m.backend not in TOLERANCES), key=lambda m: m.median_ms)
    notes = {}
    for m in measured:
        if m.backend in TOLERANCES:
            label, bound = TOLERANCES[m.backend]
            if m.max_abs_diff > bound:
                notes[m] = f" beyond the {label} bound {bound:g}"
            elif m.median_ms * LOW_PRECISION_MIN_SPEEDUP > fp32.median_ms:
                notes[m] = f" under {LOW_PRECISION_MIN_SPEEDUP:g}x the fastest fp32"
    best = min([fp32, *(m for m in measured if m.backend in TOLERANCES and m not in notes)], key=lambda m: m.median_ms)
    figures = ", ".join(
        f"{m.backend} {m.median_ms:.1f} ms" + (f" (max |diff| {m.max_abs_diff:.1e})" if m.backend != "torch" else "")
        + notes.get(m, "")
        for m in measured
    )
    return best.backend, f"{best.backend}, the fastest per chunk at batch 1: {figures}"


# An fp32 backend whose first timed chunks take this many times the fastest fp32 median so far cannot be
# chosen: it stops there (a paper-preset chunk in eager torch is about 0.5 s of a load on two cores).
CLEARLY_SLOWER, FIRST_TIMED = 1.5, 2


def measure(sample: Callable[[str], Tensor], backends: list[str], repeats: int = 5) -> list[Measured]:
    """Time ``sample(backend)`` (one chunk, the same noise every call) after a warm-up, for each backend; the
    figures in the order of ``backends``. The first (torch) gives the parity reference and is timed last,
    so that it can stop after FIRST_TIMED chunks where it is CLEARLY_SLOWER than an fp32 backend already
    timed; bf16 and int8 are always timed in full (`choose` weighs them against fp32 within 10%)."""
    reference = sample(backends[0])  # torch's warm-up
    measured = {}
    for backend in [*backends[1:], backends[0]]:
        chunk = reference if backend == backends[0] else sample(backend)  # warm-up: converts and compiles the graphs
        fastest_fp32 = min((m.median_ms for m in measured.values() if m.backend not in TOLERANCES), default=None)
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            sample(backend)
            seconds.append(time.perf_counter() - start)
            if (
                len(seconds) == FIRST_TIMED and fastest_fp32 is not None and backend not in TOLERANCES
                and 1000 * statistics.median(seconds) > CLEARLY_SLOWER * fastest_fp32
            ):
                break
        diff = float((chunk - reference).abs().max())
        measured[backend] = Measured(backend, 1000 * statistics.median(seconds), diff)
    return [measured[backend] for backend in backends]
