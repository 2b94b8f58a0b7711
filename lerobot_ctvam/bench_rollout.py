"""Deployment through LeRobot's runtime: `lerobot-rollout` on the simulated robot, sync and RTC engine
with every inpainting, on the same seeds (``ctvam-bench rollout``).

Each run is ``lerobot-rollout --robot.type=fetch_sim`` for ``--duration`` seconds; the robot runs episodes
back to back from ``--seed`` and writes their outcomes. The sim keeps wall-clock time (a period without
a command holds the arm), so the share of held steps is the exposed stall, and commands/s the effective
control frequency. A higher ``--fps`` makes the same inference latency span more control periods.
"""

import json
import sys
from pathlib import Path

from tqdm import tqdm

from lerobot_ctvam.bench_budget import _run
from lerobot_ctvam.stats import format_success

# (row name, --inference.type, --policy.inpainting)
MODES = {
    "sync": ("sync", "fci"),  # select_action: a chunk when the queue of n_action_steps runs dry
    "rtc engine, no inpainting": ("rtc", "none"),
    "rtc engine, hard": ("rtc", "hard"),
    "rtc engine, FCI": ("rtc", "fci"),
    "rtc engine, RTC guidance": ("rtc", "rtc"),
}


def run_rollout(args, fps: int, mode: str, out: Path) -> dict:
    inference, inpainting = MODES[mode]
    results = out / f"fps{fps}_{inference}_{inpainting}.json"
    if not results.exists():  # resumable
        _run(
            [
                str(Path(sys.executable).with_name("lerobot-rollout")), "--robot.type=fetch_sim",
                f"--robot.task={args.robot_task}", f"--robot.seed={args.seed}", f"--robot.fps={fps}",
                f"--robot.image_size={args.image_size}", f"--robot.results_path={results}",
                f"--policy.path={args.policy_path}", f"--policy.inpainting={inpainting}",
                f"--inference.type={inference}", f"--task={args.task}", f"--fps={fps}",
                f"--duration={args.duration}", "--device=cpu", "--return_to_initial_position=false",
                "--play_sounds=false",
            ],
            out / f"fps{fps}_{inference}_{inpainting}.log",
        )  # fmt: skip
    return json.loads(results.read_text())["summary"]


def bench_rollout(args) -> str:
    out = Path(args.output_dir) / "rollout"
    out.mkdir(parents=True, exist_ok=True)
    runs = [(fps, mode) for fps in args.fps for mode in MODES]
    rows = [
        "| fps | mode | success [95% CI] | held steps % | commands/s | action jump mean/max |",
        "|---|---|---|---|---|---|",
    ]
    for fps, mode in tqdm(runs, desc="rollout", unit="run"):
        s = run_rollout(args, fps, mode, out)
        held = 100 * s["held_steps"] / max(s["steps"], 1)
        jumps = f"{s['action_jump_mean']:.3f}/{s['action_jump_max']:.3f}" if s["action_jump_mean"] is not None else "-"
        success = format_success(s["successes"], s["episodes"]) if s["episodes"] else "no episode finished"
        rows.append(
            f"| {fps} | {mode} | {success} | {held:.1f} | "
            f"{s['commands_per_s']:.1f} | {jumps} |"
        )
    return (
        f"`{args.robot_task}` from seed {args.seed}, {args.duration:.0f} s per run (episodes run back to back; "
        "solved starts are drawn again). Held steps: control periods without a command (the exposed stall). "
        "Action jump: the largest change of a command over one step (max norm, actions in [-1, 1]).\n\n"
        + "\n".join(rows)
    )


def add_rollout_args(sub) -> None:
    p = sub.add_parser("rollout", help="lerobot-rollout on the simulated robot: sync vs the RTC engine with each inpainting")
    p.add_argument("--policy.path", dest="policy_path", required=True, help="a CT-VAM checkpoint trained on the Fetch suite")
    p.add_argument("--robot.task", dest="robot_task", default="reach", help="the Fetch task the simulated robot runs")
    p.add_argument("--task", default="reach the red target", help="the task sentence given to the policy")
    p.add_argument("--fps", type=int, nargs="+", default=[25, 100], help="control rates (the sim keeps wall time)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per run")
    p.add_argument("--seed", type=int, default=1000, help="first episode's seed (beyond the recorded ones)")
    p.add_argument("--image_size", type=int, default=96, help="camera frames, as the policy was trained on")
    p.add_argument("--output_dir", default="outputs/bench", help="runs go to OUTPUT_DIR/rollout")
