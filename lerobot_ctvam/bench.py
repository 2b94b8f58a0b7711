"""`ctvam-bench`: inference latency, FLOPs and training throughput of CT-VAM against LeRobot's policies.

    ctvam-bench latency            # per-chunk latency (median, p95), FLOPs, GFLOP/s vs the matmul peak
    ctvam-bench train-throughput   # samples/s of forward + backward + AdamW step
    ctvam-bench success --dataset.root=DIR    # Fetch success at an equal budget: CT-VAM, diffusion, ACT
    ctvam-bench ablations --dataset.root=DIR  # the paper's ablations on the same budget
    ctvam-bench curve --train_dir=DIR --train_log=LOG  # success of every checkpoint against training minutes
    ctvam-bench rollout --policy.path=DIR   # lerobot-rollout on the simulated robot: sync vs RTC engine modes
    ctvam-bench perception --policy.path=DIR --dataset.root=DIR  # the perception head's error per target dimension

Latency and throughput give every policy the same LIBERO-shaped inputs (two RGB cameras, 8-D state,
7-D action); success and ablations train on a recorded Fetch dataset (see bench_budget.py). All use
random initial weights (no pretrained weight can be downloaded here). Each table is printed and
written, with the command and the machine it ran on, to OUTPUT_DIR/<bench>/table.md (plots in its
img/); ``--docs=docs/benchmarks.md`` also replaces the bench's section there (between markers) and
copies the plots next to it.
"""

import argparse
import multiprocessing
import os
import platform
import re
import resource
import shlex
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from unittest import mock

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

from lerobot_ctvam import bench_budget, bench_rollout, learning_curve, perception_check
from lerobot_ctvam.bench_plots import plot_latency, plot_success
from lerobot_ctvam.configuration_ctvam import LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY
from lerobot_ctvam.flow import euler_sample, uniform_noise
from lerobot_ctvam.processor_ctvam import OBS_TASK_ID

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


def matmul_peak(dtype: torch.dtype, n: int = 2048, repeats: int = 10, budget_s: float = 10.0) -> tuple[float, int]:
    """(GFLOP/s, size) of an n x n matmul on this machine, measured now; at 512 x 512 where this dtype is
    so slow (bf16 emulated on a CPU without bf16 units: about 1 GFLOP/s) that n x n would take minutes."""
    small = torch.randn(512, 512, dtype=dtype)
    if min(timed(lambda: small @ small, 2)) * (n / 512) ** 3 * (repeats + 1) > budget_s:
        n = 512
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    best = min(timed(lambda: a @ b, repeats))
    return 2 * n**3 / best / 1e9, n


def bf16_emulated(peak32: float, peak16: float) -> str | None:
    """Why bf16 rows are not run, if this CPU's bf16 matmuls are emulated (a tenth of fp32's rate or less:
    a bf16 row of the paper preset would take ten minutes or more); None where bf16 runs natively or nearly."""
    if peak16 > peak32 / 10:
        return None
    return f"bf16 matmuls run at {peak16:.1f} GFLOP/s on this CPU against fp32's {peak32:.0f} (no bf16 units)"


def p95(values: list[float]) -> float:
    return statistics.quantiles(values, n=20)[-1] if len(values) > 1 else values[0]


LATENCY_ROWS = [
    ("ctvam paper", 224),
    ("ctvam paper openvino", 224),
    ("ctvam paper openvino_bf16", 224),
    ("ctvam paper bf16 autocast", 224),
    ("ctvam paper, K/V recomputed every step", 224),
    ("ctvam small", 96),
    ("ctvam small openvino", 96),
    ("diffusion", 224),
    ("act", 224),
    ("multi_task_dit", 224),
]


def backend_of(name: str) -> str:
    return next((b for b in ("openvino_bf16", "openvino") if name.endswith(b)), "torch")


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
    (peak32, n32), (peak16, n16) = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
    no_bf16 = bf16_emulated(peak32, peak16)
    lines = [
        f"Matmul peak measured in the same run: fp32 {peak32:.0f} GFLOP/s ({n32} x {n32}), bf16 {peak16:.1f} "
        f"GFLOP/s ({n16} x {n16}).",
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
    spawn = multiprocessing.get_context("spawn")
    for name, image in tqdm(LATENCY_ROWS, desc="latency"):
        backend = backend_of(name)
        if no_bf16 and name.endswith("bf16 autocast"):
            lines.append(f"| {name} | {backend} | 2 x {image} px | | | not run: {no_bf16} | | | | | | | |")
            continue
        measure = run_row if backend == "torch" else cached_latency_row
        row = measure(name, image, repeats, spawn)
        if "error" in row:
            lines.append(f"| {name} | {backend} | 2 x {image} px | | | not run: {row['error']} | | | | | | | |")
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
    paper = {n: m for n, m in medians.items() if n.startswith("ctvam paper") and "recomputed" not in n}
    if paper and "act" in medians and "diffusion" in medians:
        fastest = min(paper, key=paper.get)
        lines += [
            "",
            f"Fastest paper-preset path: {fastest}, {paper[fastest] * 1e3:.1f} ms per chunk = "
            f"{paper[fastest] / medians['act']:.2f} x ACT, {paper[fastest] / medians['diffusion']:.2f} x Diffusion "
            "(8 DDIM steps), same run.",
        ]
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
    (peak32, _), (peak16, _) = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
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


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}"


def section(name: str, command: str, table: str) -> str:
    return f"<!-- bench:{name} -->\n```bash\n{command}\n```\n\nMachine: {machine()}.\n\n{table}\n<!-- /bench:{name} -->"


def write_section(doc: Path, name: str, block: str) -> None:
    """Replace the section between `<!-- bench:name -->` markers in ``doc`` (appended if absent)."""
    text = doc.read_text() if doc.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"<!-- bench:{re.escape(name)} -->.*?<!-- /bench:{re.escape(name)} -->", re.DOTALL)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    doc.write_text(text)


def publish(bench: str, command: str, table: str, out: Path, docs: Path | None) -> list[Path]:
    """Write the table to out/table.md (its plots are in out/img); with ``docs``, also that doc's
    section and the plots into the doc's img/. Returns the files written."""
    block = section(bench, command, table)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(block + "\n")
    written = [out / "table.md"]
    if docs is not None:
        write_section(docs, bench, block)
        written.append(docs)
        for plot in sorted((out / "img").glob("*.png")):
            (docs.parent / "img").mkdir(parents=True, exist_ok=True)
            written.append(Path(shutil.copy(plot, docs.parent / "img" / plot.name)))
    return written


def bench_equal_budget(args, entries: dict[str, bench_budget.Entry], title: str, name: str, out: Path) -> str:
    """Train and evaluate every entry (runs under ``out``); the table, with the plot ``out/img/<name>.png``."""
    budget = bench_budget.Budget(
        dataset_repo_id=args.dataset_repo_id, dataset_root=Path(args.dataset_root).resolve(), steps=args.steps,
        batch_size=args.batch_size, tasks=args.tasks, n_episodes=args.n_episodes, seed=args.seed,
        eval_seed=args.eval_seed, minutes=args.minutes,
    )
    chosen = {name: entries[name] for name in args.only} if args.only else entries
    bin_dir = Path(sys.executable).parent  # lerobot-train and lerobot-eval of this environment
    probes = tqdm(chosen.items(), desc=f"{args.bench}: timing probes", unit="run", disable=args.minutes is None)
    steps = {name: bench_budget.plan_steps(name, entry, budget, out, bin_dir) for name, entry in probes}
    rows = [
        bench_budget.train_and_eval(name, entry, budget, steps[name], out, bin_dir)
        for name, entry in tqdm(chosen.items(), desc=args.bench, unit="run")
    ]
    plot = out / "img" / f"{name}.png"
    plot_success(rows, args.tasks.split(","), args.n_episodes, plot, title)
    return bench_budget.table(rows, budget) + f"\n\n![{title}](img/{plot.name})"


def add_budget_args(sub, name: str, entries: dict, help: str) -> None:
    p = sub.add_parser(name, help=help)
    p.add_argument("--dataset.repo_id", dest="dataset_repo_id", default="local/fetch_mt")
    p.add_argument("--dataset.root", dest="dataset_root", required=True, help="a dataset written by ctvam-record")
    p.add_argument("--tasks", default="reach,push,pick_and_place", help="Fetch tasks to evaluate")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=1000, help="the same training steps for every entry")
    length.add_argument("--minutes", type=float, help="the same wall-clock training minutes for every entry instead")
    p.add_argument("--batch_size", type=int, default=16)
    p.add_argument("--n_episodes", type=int, default=50, help="evaluation episodes per task")
    p.add_argument("--seed", type=int, default=1000, help="training seed")
    p.add_argument("--eval_seed", type=int, default=100000, help="first evaluation seed (beyond the recorded ones)")
    p.add_argument("--output_dir", default="outputs/bench", help=f"runs go to OUTPUT_DIR/{name}/<entry>")
    p.add_argument("--only", nargs="*", choices=sorted(entries), help="run a subset of the entries")


def add_docs_arg(p) -> None:
    p.add_argument("--docs", type=Path, help="also replace this bench's section in this markdown file (e.g. docs/benchmarks.md)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="bench", required=True)
    lat = sub.add_parser("latency", help="per-chunk inference latency and FLOPs")
    lat.add_argument("--repeats", type=int, default=20)
    thr = sub.add_parser("train-throughput", help="training samples/s")
    thr.add_argument("--batch_size", type=int, default=8)
    thr.add_argument("--repeats", type=int, default=5)
    for p in (lat, thr):
        p.add_argument("--output_dir", default="outputs/bench", help="the table goes to OUTPUT_DIR/<bench>/table.md")
    add_budget_args(sub, "success", bench_budget.POLICIES, "Fetch success of CT-VAM, diffusion, ACT at one budget")
    add_budget_args(sub, "ablations", bench_budget.ABLATIONS, "CT-VAM ablations at one budget")
    curve = sub.add_parser("curve", help="async FCI success of every checkpoint of a run against training minutes")
    curve.add_argument("--train_dir", required=True, help="lerobot-train's --output_dir (holds checkpoints/)")
    curve.add_argument("--train_log", required=True, help="lerobot-train's log (its first line starts the clock)")
    curve.add_argument("--tasks", default="reach,push,pick_and_place")
    curve.add_argument("--n_episodes", type=int, default=50, help="evaluation episodes per task")
    curve.add_argument("--seed", type=int, default=1000, help="first evaluation seed")
    curve.add_argument("--control_period_s", type=float, default=0.04)
    curve.add_argument("--overlap", type=int, default=4)
    curve.add_argument("--title", default="CT-VAM small on Fetch: async FCI success against training time")
    curve.add_argument("--output_dir", default="outputs/curve")
    perception = sub.add_parser("perception", help="the perception head's error on a dataset's frames, per task and target dimension")
    perception.add_argument("--policy.path", dest="policy_path", required=True, help="a checkpoint trained with --policy.aux_target_key")
    perception.add_argument("--dataset.repo_id", dest="dataset_repo_id", default="local/fetch_mt")
    perception.add_argument("--dataset.root", dest="dataset_root", required=True, help="e.g. held-out episodes from ctvam-record --positions=true")
    perception.add_argument("--batch_size", type=int, default=32)
    perception.add_argument("--unit", default="cm", help="the unit the table prints in")
    perception.add_argument("--unit_scale", type=float, default=100.0, help="dataset units to --unit (ctvam-record stores metres)")
    perception.add_argument("--output_dir", default="outputs/bench", help="the table goes to OUTPUT_DIR/perception/table.md")
    bench_rollout.add_rollout_args(sub)
    for p in (lat, thr, sub.choices["success"], sub.choices["ablations"], sub.choices["rollout"], perception):
        add_docs_arg(p)
    return parser


def main() -> None:
    args = build_parser().parse_args()
    if args.bench == "curve":
        print(learning_curve.evaluate_curve(args))
        print(f"\nplot: {Path(args.output_dir) / 'learning_curve.png'}")
        return
    # An equal-minutes run is its own benchmark beside the equal-steps one: its own runs, docs section and plot.
    name = args.bench + ("_minutes" if getattr(args, "minutes", None) is not None else "")
    out = Path(args.output_dir) / name
    if args.bench == "latency":
        table = bench_latency(args.repeats, out / "img")
    elif args.bench == "train-throughput":
        table = bench_train_throughput(args.batch_size, args.repeats)
    elif args.bench == "rollout":
        table = bench_rollout.bench_rollout(args)
    elif args.bench == "perception":
        errors = perception_check.perception_errors(args.policy_path, args.dataset_repo_id, args.dataset_root, args.batch_size)
        table = perception_check.table(errors, args.unit_scale, args.unit)
    elif args.bench == "success":
        budget = "an equal wall-clock training budget" if name.endswith("_minutes") else "an equal training budget"
        table = bench_equal_budget(args, bench_budget.POLICIES, f"Fetch success at {budget}", name, out)
    else:
        table = bench_equal_budget(args, bench_budget.ABLATIONS, "CT-VAM ablations at an equal training budget", name, out)
    print(table)
    written = publish(name, "ctvam-bench " + shlex.join(sys.argv[1:]), table, out, args.docs)
    print("\nwritten: " + ", ".join(map(str, written)))


if __name__ == "__main__":
    main()
