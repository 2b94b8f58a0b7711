"""Success against training minutes: every checkpoint of one lerobot-train run, evaluated with async FCI.

    ctvam-bench curve --train_dir=OUT/train --train_log=OUT/train.log --tasks=reach,push,pick_and_place \\
        --n_episodes=50 --seed=1000 --output_dir=OUT/curve

Each checkpoint (``--save_freq`` of the run) is evaluated by ``ctvam-eval-async --modes='[fci]'`` on the
same seeds; its training minutes are the checkpoint's write time minus the first line of the training
log. Prints a markdown table (success with Wilson 95% intervals) and writes a plot.
"""

import json
import re
import sys
from datetime import datetime
from pathlib import Path

from lerobot_ctvam.bench.budget import run_logged
from lerobot_ctvam.bench.plots import plot_curve
from lerobot_ctvam.stats import format_success

LOG_TIME = re.compile(r"(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})")


def training_start(train_log: Path) -> float:
    for line in train_log.read_text(errors="replace").splitlines():
        if match := LOG_TIME.search(line):
            return datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S").timestamp()
    raise ValueError(f"No timestamped line in {train_log}; pass the log lerobot-train wrote.")


def checkpoints(train_dir: Path) -> list[tuple[int, Path]]:
    found = sorted(
        (int(d.name), d / "pretrained_model") for d in (train_dir / "checkpoints").glob("[0-9]*") if d.is_dir()
    )
    if not found:
        raise ValueError(f"No checkpoints under {train_dir / 'checkpoints'}.")
    return found


def evaluate_curve(args) -> str:
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = training_start(Path(args.train_log))
    bin_dir = Path(sys.executable).parent
    tasks = args.tasks.split(",")
    points = []
    for step, model in checkpoints(Path(args.train_dir)):
        eval_dir = out / f"step_{step:06d}"
        info_file = eval_dir / "eval_async_info.json"
        if not info_file.exists():  # resumable: a finished checkpoint is not evaluated again
            run_logged(
                [
                    str(bin_dir / "ctvam-eval-async"), f"--policy.path={model}", "--env.type=fetch",
                    f"--env.task={args.tasks}", f"--eval.n_episodes={args.n_episodes}", "--eval.batch_size=1",
                    "--modes=[fci]", f"--control_period_s={args.control_period_s}", f"--overlap={args.overlap}",
                    f"--seed={args.seed}", f"--output_dir={eval_dir}",
                ],
                out / f"eval_step_{step:06d}.log",
            )
        results = json.loads(info_file.read_text())["per_episode"]
        minutes = ((model / "model.safetensors").stat().st_mtime - start) / 60
        wins = {task: sum(e["success"] for e in results[task]["fci"]) for task in tasks}
        points.append({"step": step, "minutes": minutes, "wins": wins, "n": len(results[tasks[0]]["fci"])})
    plot_curve(points, tasks, out / "learning_curve.png", title=args.title)
    header = f"| step | train min | {' | '.join(tasks)} |\n|---|---|{'---|' * len(tasks)}"
    rows = [
        f"| {p['step']} | {p['minutes']:.1f} | " + " | ".join(format_success(p["wins"][t], p["n"]) for t in tasks) + " |"
        for p in points
    ]
    (out / "learning_curve.json").write_text(json.dumps(points, indent=2))
    return "\n".join([header, *rows])
