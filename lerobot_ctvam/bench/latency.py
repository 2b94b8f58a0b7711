"""`ctvam-bench latency` and `ctvam-bench train-throughput`: per-chunk latency, FLOPs against the matmul
peak, and training samples/s of CT-VAM beside LeRobot's policies on the same LIBERO-shaped inputs (two RGB
cameras, 8-D state, 7-D action) with random initial weights."""

import multiprocessing
import os
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from unittest import mock

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class, make_policy_config
from lerobot.utils.constants import (
    ACTION,
    OBS_LANGUAGE_ATTENTION_MASK,
    OBS_LANGUAGE_TOKENS,
    OBS_STATE,
)
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from lerobot_ctvam.bench.plots import plot_latency
from lerobot_ctvam.configuration_ctvam import LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY
from lerobot_ctvam.processor_ctvam import OBS_TASK_ID
from lerobot_ctvam.runtime.openvino_backend import cpu_capabilities, openvino_core
from lerobot_ctvam.sampling.flow import euler_sample, uniform_noise

STATE_DIM, ACTION_DIM, N_TASKS = 8, 7, 10


def features(image: int) -> tuple[dict, dict]:
    cams = {k: PolicyFeature(FeatureType.VISUAL, (3, image, image)) for k in (LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY)}
    return {**cams, OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,))}, {
        ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))
    }


def random_clip_dirs(root: Path) -> tuple[str, str]:
    """multi_task_dit loads CLIP with from_pretrained: save randomly initialised CLIP-B/16 models locally."""
    from transformers import (
        CLIPTextConfig,
        CLIPTextModel,
        CLIPVisionConfig,
        CLIPVisionModel,
    )

    vision, text = root / "clip_vision", root / "clip_text"
    CLIPVisionModel(CLIPVisionConfig(patch_size=16, image_size=224)).save_pretrained(vision)
    CLIPTextModel(CLIPTextConfig()).save_pretrained(text)
    return str(vision), str(text)


def make_policy(name: str, image: int, tmp: Path):
    """(policy, chunk length) for one benchmark row; every policy predicts an action chunk per call."""
    inputs, outputs = features(image)
    # one observation frame for every policy (diffusion and multi_task_dit default to two)
    common = dict(device="cpu", input_features=inputs, output_features=outputs, n_obs_steps=1)
    if name.startswith("ctvam"):
        preset = "paper" if "paper" in name else "small"
        cfg = make_policy_config(
            "ctvam", preset=preset, image_size=image, tasks=[f"task {i}" for i in range(N_TASKS)],
            inference_autocast_bf16=name.endswith("bf16 autocast"), inference_backend=backend_of(name), **common,
        )
    elif name == "diffusion":  # DDIM with 8 sampling steps, as the paper compares
        cfg = make_policy_config(
            "diffusion", pretrained_backbone_weights=None, horizon=16, n_action_steps=8,
            noise_scheduler_type="DDIM", num_inference_steps=8, **common,
        )
    elif name == "act":
        cfg = make_policy_config("act", pretrained_backbone_weights=None, chunk_size=8, n_action_steps=8, **common)
    elif name == "multi_task_dit":  # its flow-matching objective, 8 Euler steps
        vision, text = random_clip_dirs(tmp)
        cfg = make_policy_config(
            "multi_task_dit", objective="flow_matching", num_integration_steps=8, horizon=16, n_action_steps=8,
            vision_encoder_name=vision, text_encoder_name=text, image_crop_shape=None, **common,
        )
    else:
        raise ValueError(f"Unknown benchmark policy '{name}'.")
    policy = get_policy_class(cfg.type)(cfg)
    return policy.eval()


def make_batch(policy, image: int, batch_size: int, train: bool) -> dict[str, torch.Tensor]:
    cfg = policy.config
    # diffusion and multi_task_dit train on (B, T, ...) observations; ACT and CT-VAM (T=1) on (B, ...)
    time_axis = (1,) if train and cfg.type in ("diffusion", "multi_task_dit") else ()
    batch = {k: torch.rand(batch_size, *time_axis, 3, image, image) for k in (LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY)}
    batch[OBS_STATE] = torch.randn(batch_size, *time_axis, STATE_DIM)
    batch[OBS_TASK_ID] = torch.randint(0, N_TASKS, (batch_size,))
    batch[OBS_LANGUAGE_TOKENS] = torch.randint(0, 49000, (batch_size, 77))
    batch[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones(batch_size, 77, dtype=torch.bool)
    if train:
        horizon = getattr(cfg, "chunk_size", None) or cfg.horizon
        batch[ACTION] = torch.rand(batch_size, horizon, ACTION_DIM) * 2 - 1
        batch["action_is_pad"] = torch.zeros(batch_size, horizon, dtype=torch.bool)
    return batch


def predict_fn(name: str, policy, batch) -> Callable[[], torch.Tensor]:
    if name == "ctvam paper, K/V recomputed every step":  # the caching baseline: full network per Euler step
        obs = policy._observation(policy._remember(batch))
        noise = uniform_noise((1, policy.config.chunk_size, ACTION_DIM))
        return lambda: euler_sample(
            lambda a, tau: policy.model.velocity(a, tau, policy.model.encode(obs)), noise, policy.config.num_inference_steps
        )

    def predict():  # after reset, select_action computes a whole chunk: the per-chunk latency
        policy.reset()
        return policy.select_action(dict(batch))

    return predict


def timed(fn: Callable, repeats: int) -> list[float]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def flops_of(fn: Callable) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


def torch_matmul_gflops(dtype: torch.dtype, n: int = 2048, repeats: int = 10, budget_s: float = 10.0) -> tuple[float, int]:
    """(GFLOP/s, size) of torch's n x n matmul; at 512 x 512 where this dtype is so slow (bf16 emulated on a
    CPU without bf16 units: about 1 GFLOP/s) that n x n would take minutes."""
    small = torch.randn(512, 512, dtype=dtype)
    if min(timed(lambda: small @ small, 2)) * (n / 512) ** 3 * (repeats + 1) > budget_s:
        n = 512
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n**3 / min(timed(lambda: a @ b, repeats)) / 1e9, n


def openvino_matmul_gflops(precision: str, n: int, repeats: int) -> float | None:
    """GFLOP/s of an n x n MatMul graph compiled by OpenVINO's CPU plugin at `precision` ("f32", "bf16"), with
    the threads the backend gives it; None where OpenVINO is missing or would not run that precision (it
    runs a bf16 hint in fp32 on a CPU without bf16 units)."""
    capabilities = cpu_capabilities()
    if capabilities is None or (precision == "bf16" and "BF16" not in capabilities):
        return None
    from openvino import Model, opset13

    x = opset13.parameter([n, n], np.float32)
    graph = Model([opset13.matmul(x, opset13.constant(np.random.rand(n, n).astype(np.float32)), False, False)], [x])
    properties = {"INFERENCE_PRECISION_HINT": precision, "INFERENCE_NUM_THREADS": torch.get_num_threads()}
    request = openvino_core().compile_model(graph, "CPU", properties).create_infer_request()
    inputs = [np.random.rand(n, n).astype(np.float32)]
    return 2 * n**3 / min(timed(lambda: request.infer(inputs), repeats)) / 1e9


def matmul_peak(dtype: torch.dtype, sizes: tuple[int, ...] = (1024, 2048), repeats: int = 10, budget_s: float = 10.0) -> tuple[float, str]:
    """The fastest square matmul at `dtype` this machine runs now, in GFLOP/s, and what ran it: torch's or
    OpenVINO's at each size, whichever is fastest (on a Zen 5 EPYC torch's fp32 matmul ran at half
    OpenVINO's rate, so a torch-only peak put OpenVINO's chunk above 100% of it)."""
    precision = "bf16" if dtype == torch.bfloat16 else "f32"
    measured, torch_fell_back = [], False
    for n in sorted(sizes):
        if not torch_fell_back:  # a dtype too slow for n runs 512 x 512 instead, and so for any larger n
            gflops, size = torch_matmul_gflops(dtype, n, repeats, budget_s)
            measured.append((gflops, f"torch, {size} x {size}"))
            torch_fell_back = size < n
        gflops = openvino_matmul_gflops(precision, n, repeats)
        if gflops is not None:
            measured.append((gflops, f"OpenVINO, {n} x {n}"))
    return max(measured)


def bf16_emulated(peak32: float, peak16: float) -> str | None:
    """Why bf16 rows are not run, if this CPU's bf16 matmuls are emulated (a tenth of fp32's rate or less:
    a bf16 row of the paper preset would take ten minutes or more); None where bf16 runs natively or nearly."""
    if peak16 > peak32 / 10:
        return None
    return f"bf16 matmuls run at {peak16:.1f} GFLOP/s on this CPU against fp32's {peak32:.0f} (no bf16 units)"


def p95(values: list[float]) -> float:
    return statistics.quantiles(values, n=20)[-1] if len(values) > 1 else values[0]


# A chunk within this of eager fp32 computes what the paper's does (bf16 and int8 rows move it by ~1e-2).
FP32_PARITY = 1e-5

LATENCY_ROWS = [
    ("ctvam paper", 224),
    ("ctvam paper openvino", 224),
    ("ctvam paper openvino_bf16", 224),
    ("ctvam paper openvino_int8", 224),
    ("ctvam paper bf16 autocast", 224),
    ("ctvam paper, K/V recomputed every step", 224),
    ("ctvam small", 96),
    ("ctvam small openvino", 96),
    ("diffusion", 224),
    ("act", 224),
    ("multi_task_dit", 224),
]
# The ways to compute the paper preset's chunk (the recomputing row is the caching baseline, not a way).
LATENCY_PAPER_PATHS = [n for n, _ in LATENCY_ROWS if n.startswith("ctvam paper") and "recomputed" not in n]


def backend_of(name: str) -> str:
    return next((b for b in ("openvino_bf16", "openvino_int8", "openvino") if name.endswith(b)), "torch")


def latency_row(name: str, image: int, repeats: int) -> dict:
    """One row, measured in a fresh process (`bench_latency` runs each so), so peak RSS is the row's own."""
    torch.manual_seed(0)  # the same weights in every process, so a cached graph's key matches
    with tempfile.TemporaryDirectory() as tmp, torch.inference_mode():
        start = time.perf_counter()
        policy = make_policy(name.split(",")[0] if name.startswith("ctvam") else name, image, Path(tmp))
        batch = make_batch(policy, image, 1, train=False)
        fn = predict_fn(name, policy, batch)
        try:
            fn()  # the first chunk converts and compiles where the backend does
        except RuntimeError as error:  # a backend this CPU cannot run (openvino_bf16 without bf16 units)
            if backend_of(name) == "torch":
                raise
            return {"name": name, "image": image, "error": str(error).split(";")[0]}
        startup = time.perf_counter() - start
        times = timed(fn, repeats)
        row = {"name": name, "image": image, "times": times, "startup_s": startup}
        row["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        row["params"] = sum(p.numel() for p in policy.parameters()) / 1e6
        row["horizon"] = getattr(policy.config, "chunk_size", None) or policy.config.horizon
        backend = backend_of(name)
        if backend != "torch":  # the same weights and noise in eager torch: FLOPs and the parity
            noise = uniform_noise((1, policy.config.chunk_size, ACTION_DIM))
            policy.reset()
            fast = policy.predict_action_chunk(dict(batch), noise=noise.clone())
            policy.config.inference_backend = "torch"
            policy.reset()
            eager = policy.predict_action_chunk(dict(batch), noise=noise.clone())
            row["max_abs"] = (fast - eager).abs().max().item()
        row["gflop"] = flops_of(fn) / 1e9
    return row


def run_row(name: str, image: int, repeats: int, spawn) -> dict:
    with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
        row = pool.submit(latency_row, name, image, repeats).result()
    if "error" not in row:
        row["startup"], row["rss"] = f"{row['startup_s']:.1f}", f"{row['rss_mib']:.0f}"
    return row


def cached_latency_row(name: str, image: int, repeats: int, spawn) -> dict:
    """An OpenVINO row twice, in fresh processes sharing an empty LeRobot home (its graph cache)."""
    # LeRobot reads HF_LEROBOT_HOME when the spawned process imports it; patch.dict restores it after.
    with tempfile.TemporaryDirectory() as tmp, mock.patch.dict(os.environ, {"HF_LEROBOT_HOME": tmp}):
        cold = run_row(name, image, repeats, spawn)
        if "error" in cold:
            return cold
        row = run_row(name, image, repeats, spawn)
    row["startup"] = f"{cold['startup_s']:.1f} / {row['startup_s']:.1f}"
    row["rss"] = f"{cold['rss_mib']:.0f} / {row['rss_mib']:.0f}"
    return row


def bench_latency(repeats: int, img_dir: Path) -> str:
    peaks_before = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
    no_bf16 = bf16_emulated(peaks_before[0][0], peaks_before[1][0])
    measured = []  # (name, image, backend, the row's figures or why it was not run), in the table's order
    spawn = multiprocessing.get_context("spawn")
    for name, image in tqdm(LATENCY_ROWS, desc="latency"):
        backend = backend_of(name)
        if no_bf16 and name.endswith("bf16 autocast"):
            measured.append((name, image, backend, no_bf16))
            continue
        row = (run_row if backend == "torch" else cached_latency_row)(name, image, repeats, spawn)
        measured.append((name, image, backend, row.get("error", row)))
    # Another process on the cores for a while can halve one measurement (it did once, during the peak before
    # the rows, which then ran at full speed): the larger of two, taken minutes apart.
    peaks_after = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
    (peak32, by32), (peak16, by16) = (max(before, after) for before, after in zip(peaks_before, peaks_after, strict=True))
    lines = [
        f"Matmul peak measured in the same run (the faster of torch and OpenVINO, the larger of a measurement "
        f"before the rows and one after): fp32 {peak32:.0f} GFLOP/s ({by32}), bf16 {peak16:.1f} GFLOP/s ({by16}).",
        "Each row runs in a fresh process: start-up is building the policy plus its first chunk (OpenVINO's",
        "conversion and compilation included), peak RSS that process's. OpenVINO rows run twice, each in a",
        "fresh process: a cold start that converts the graphs and saves them, then one that compiles the saved",
        "graphs (start-up and RSS: cold / cached; latency: the second). Max abs: the normalised chunk against",
        "eager torch fp32 on the same weights and noise.",
        "",
        "| policy | backend | images | params | chunk | median ms | p95 ms | GFLOP/chunk | GFLOP/s | % of peak "
        "| start-up s | peak RSS MiB | max abs vs eager |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    bars, medians = [], {}
    exact = {}  # paper-preset rows that compute the fp32 chunk (eager, or within 1e-5 of it): name -> % of peak
    for name, image, backend, row in measured:
        if isinstance(row, str):
            lines.append(f"| {name} | {backend} | 2 x {image} px | | | not run: {row} | | | | | | | |")
            continue
        med, gflop = statistics.median(row["times"]), row["gflop"]
        peak = peak16 if "bf16" in name else peak32
        parity = f"{row['max_abs']:.1e}" if "max_abs" in row else ""
        lines.append(
            f"| {name} | {backend} | 2 x {image} px | {row['params']:.1f}M | {row['horizon']} | {med * 1e3:.1f} "
            f"| {p95(row['times']) * 1e3:.1f} | {gflop:.2f} | {gflop / med:.0f} | {100 * gflop / med / peak:.0f}% "
            f"| {row['startup']} | {row['rss']} | {parity} |"
        )
        bars.append((f"{name} ({image} px)", med * 1e3, p95(row["times"]) * 1e3))
        medians[name] = med
        if name in LATENCY_PAPER_PATHS and "bf16" not in name and row.get("max_abs", 0.0) <= FP32_PARITY:
            exact[name] = 100 * gflop / med / peak32
    paper = {n: m for n, m in medians.items() if n in LATENCY_PAPER_PATHS}
    if paper and "act" in medians and "diffusion" in medians:
        fastest = min(paper, key=paper.get)
        lines += [
            "",
            f"Fastest paper-preset path: {fastest}, {paper[fastest] * 1e3:.1f} ms per chunk = "
            f"{paper[fastest] / medians['act']:.2f} x ACT, {paper[fastest] / medians['diffusion']:.2f} x Diffusion "
            "(8 DDIM steps), same run.",
        ]
        fp32 = min(exact, key=lambda n: medians[n])  # eager torch at least
        lines.append(
            f"Fastest paper-preset path with fp32 parity (max abs <= {FP32_PARITY:g}): {fp32}, {medians[fp32] * 1e3:.1f} "
            f"ms per chunk, {exact[fp32]:.0f}% of the fp32 peak, {medians[fp32] / medians['diffusion']:.2f} x Diffusion."
        )
    plot_latency(bars, img_dir / "latency.png", "Per-chunk inference latency, batch 1, CPU")
    lines += ["", "![Per-chunk latency](img/latency.png)"]
    return "\n".join(lines)


THROUGHPUT_ROWS = [
    ("ctvam paper", 224),
    ("ctvam paper bf16 autocast", 224),
    ("ctvam small", 96),
    ("ctvam small bf16 autocast", 96),
    ("diffusion", 224),
    ("act", 224),
    ("multi_task_dit", 224),
]


def bench_train_throughput(batch_size: int, repeats: int) -> str:
    lines = [
        f"Batch size {batch_size}; forward + backward + AdamW step, fp32 weights. bf16 autocast: the forward",
        "under torch's CPU autocast, as `lerobot-train --policy.use_amp=true` trains (through accelerate).",
        "",
        "| policy | images | trainable params | s/step (median) | samples/s |",
        "|---|---|---|---|---|",
    ]
    # Training runs in torch: its own matmul rates say whether bf16 is emulated.
    (peak32, _), (peak16, _) = torch_matmul_gflops(torch.float32), torch_matmul_gflops(torch.bfloat16)
    no_bf16 = bf16_emulated(peak32, peak16)
    with tempfile.TemporaryDirectory() as tmp:
        for name, image in tqdm(THROUGHPUT_ROWS, desc="train throughput"):
            if no_bf16 and name.endswith("bf16 autocast"):
                lines.append(f"| {name} | 2 x {image} px | | not run: {no_bf16} | |")
                continue
            policy = make_policy(name.removesuffix(" bf16 autocast"), image, Path(tmp)).train()
            params = [p for p in policy.parameters() if p.requires_grad]
            optim = torch.optim.AdamW(params, lr=1e-4)
            batch = make_batch(policy, image, batch_size, train=True)
            autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=name.endswith("bf16 autocast"))

            def step():
                with autocast:
                    loss, _ = policy.forward(dict(batch))
                optim.zero_grad()
                loss.backward()
                optim.step()

            med = statistics.median(timed(step, repeats))
            lines.append(
                f"| {name} | 2 x {image} px | {sum(p.numel() for p in params) / 1e6:.1f}M | {med:.2f} | {batch_size / med:.1f} |"
            )
    return "\n".join(lines)
