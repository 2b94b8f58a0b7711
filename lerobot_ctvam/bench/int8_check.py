"""``ctvam-bench int8-check --policy.path=DIR``: does a checkpoint's int8 OpenVINO graph still solve the task?

lerobot-eval runs the checkpoint twice from the same Fetch seeds, with ``--policy.inference_backend=openvino``
(fp32) and ``openvino_int8``. int8 passes where its success on every task lies inside fp32's 95% Wilson
interval. The record (runtime/int8_success.py) goes into the checkpoint folder, where
``--policy.inference_backend=auto`` reads it; the table gives both backends' success, the chunk's time at
batch 1 on this CPU (torch, OpenVINO fp32 and int8) and how far int8 moves one chunk. The default seeds are
the validation seeds: taking int8 is a choice.
"""

import json
import shutil
import sys
from importlib.metadata import version
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from tqdm import tqdm

from lerobot_ctvam.bench.budget import EVAL_SEEDS, lerobot_eval
from lerobot_ctvam.bench.publish import cpu_name
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime import int8_success
from lerobot_ctvam.stats import format_success

BACKENDS = {"fp32": "openvino", "int8": "openvino_int8"}


def add_int8_check_args(sub) -> None:
    p = sub.add_parser("int8-check", help="Fetch success of a checkpoint with int8 OpenVINO graphs against fp32; the record auto reads")
    p.add_argument("--policy.path", dest="policy_path", required=True, help="a checkpoint folder (pretrained_model)")
    p.add_argument("--tasks", default="reach,push,pick_and_place", help="Fetch tasks to evaluate")
    p.add_argument("--n_episodes", type=int, default=50, help="episodes per task and backend")
    p.add_argument("--seed", type=int, default=EVAL_SEEDS["validation"], help="first evaluation seed")
    p.add_argument("--output_dir", default="outputs/bench", help="the runs go to OUTPUT_DIR/int8-check/")


def bench_int8_check(args, out: Path) -> str:
    checkpoint = Path(args.policy_path)
    if not (checkpoint / "config.json").is_file():
        raise SystemExit(
            f"--policy.path={checkpoint}: not a checkpoint folder (config.json missing). The check is written beside "
            "the weights: for a Hub checkpoint, `huggingface-cli download REPO --local-dir DIR` first."
        )
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.inference_backend = "torch"  # each backend is built and timed below
    policy = CTVAMPolicy.from_pretrained(checkpoint, config=config).eval()
    timings = policy._measure_backends(["torch", *BACKENDS.values()])  # as `auto` measures them
    counts = {task: {} for task in args.tasks.split(",")}
    out.mkdir(parents=True, exist_ok=True)
    for label, backend in tqdm(BACKENDS.items(), desc="int8-check: lerobot-eval", unit="backend"):
        runs = out / f"eval_{label}"
        shutil.rmtree(runs, ignore_errors=True)  # always this checkpoint's own episodes
        groups = lerobot_eval(checkpoint, [f"--policy.inference_backend={backend}"], args.tasks, args.n_episodes,
                              args.seed, runs, Path(sys.executable).parent)
        for task, group in groups.items():
            counts[task][label] = [group["n_success"], group["n_episodes"]]
    about = {
        "env": "fetch", "first_seed": args.seed, "n_episodes": args.n_episodes, "cpu": cpu_name(),
        "versions": {name: version(name) for name in ("lerobot", "openvino", "nncf", "torch")},
        "chunk_ms": {m.backend: round(m.median_ms, 2) for m in timings},
        "max_abs_diff": timings[-1].max_abs_diff,
    }
    check = int8_success.record(policy.model, counts, **about)
    (checkpoint / int8_success.CHECK_FILE).write_text(json.dumps(check, indent=2) + "\n")
    lines = [
        f"Checkpoint `{checkpoint.name}` ({config.preset} preset); lerobot-eval, {args.n_episodes} episodes per task "
        f"from seed {args.seed}, the same seeds for both backends.",
        "",
        "| task | fp32 (`openvino`) | int8 (`openvino_int8`) | int8 inside fp32's interval |",
        "|---|---|---|---|",
    ]
    for task, by in counts.items():
        inside = int8_success.judge({task: by})[0]
        lines.append(f"| {task} | {format_success(*by['fp32'])} | {format_success(*by['int8'])} | {'yes' if inside else 'no'} |")
    figures = ", ".join(f"{m.backend} {m.median_ms:.1f} ms" for m in timings)
    lines += [
        "",
        f"Chunk at batch 1 (median of 5): {figures}; int8's chunk against torch fp32's on the same noise: max |diff| "
        f"{timings[-1].max_abs_diff:.1e}.",
        f"**int8 {'passed' if check['passed'] else 'failed'}** (`{int8_success.CHECK_FILE}`, written beside the weights: "
        f"`--policy.inference_backend=auto` {'may now take' if check['passed'] else 'leaves out'} int8 for these weights "
        "where the CPU has VNNI or AMX and int8 measures fastest).",
    ]
    return "\n".join(lines)
