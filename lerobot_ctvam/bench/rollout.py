"""Deployment through LeRobot's runtime: `lerobot-rollout` on the simulated robot, sync and RTC engine
with every inpainting, on the same seeds (``ctvam-bench rollout``).

Each run is ``lerobot-rollout --robot.type=fetch_sim`` for ``--duration`` seconds; the robot runs episodes
one after another from ``--seed`` and writes their outcomes. The sim keeps robot time (a period without a
command holds the arm), so the share of held steps is the exposed stall, and the commanded share of the
control rate the effective frequency. More Euler steps (``--num_inference_steps``) slow the same trained
policy down, so that its latency spans several control periods.
"""

import json
import sys
from pathlib import Path

from tqdm import tqdm

from lerobot_ctvam.bench.budget import run_logged
from lerobot_ctvam.stats import format_success

# (row name, --inference.type, --policy.inpainting)
MODES = {
    "sync": ("sync", "fci"),  # select_action: a chunk when the queue of n_action_steps runs dry
    "rtc engine, no inpainting": ("rtc", "none"),
    "rtc engine, hard": ("rtc", "hard"),
    "rtc engine, FCI": ("rtc", "fci"),
    "rtc engine, RTC guidance": ("rtc", "rtc"),
}


def run_rollout(args, euler_steps: int, mode: str, out: Path) -> dict:
    inference, inpainting = MODES[mode]
    name = f"{args.robot_task}_euler{euler_steps}_{inference}_{inpainting}"
    results = out / f"{name}.json"
    if not results.exists():  # resumable
        run_logged(
            [
                str(Path(sys.executable).with_name("lerobot-rollout")), "--robot.type=fetch_sim",
                f"--robot.task={args.robot_task}", f"--robot.seed={args.seed}", f"--robot.fps={args.fps}",
                f"--robot.image_size={args.image_size}", f"--robot.results_path={results}",
                f"--policy.path={args.policy_path}", f"--policy.inpainting={inpainting}",
                f"--policy.num_inference_steps={euler_steps}", f"--inference.type={inference}", f"--task={args.task}",
                f"--fps={args.fps}",
                f"--duration={args.duration}", "--device=cpu", "--return_to_initial_position=false",
                "--play_sounds=false",
            ],
            out / f"{name}.log",
        )  # fmt: skip
    return json.loads(results.read_text())["summary"]


def bench_rollout(args) -> str:
    out = Path(args.output_dir) / "rollout"
    out.mkdir(parents=True, exist_ok=True)
    runs = [(steps, mode) for steps in args.num_inference_steps for mode in MODES]
    rows = [
        "| Euler steps | mode | success [95% CI] | held steps % | commands Hz | action jump mean/max |",
        "|---|---|---|---|---|---|",
    ]
    for euler_steps, mode in tqdm(runs, desc="rollout", unit="run"):
        s = run_rollout(args, euler_steps, mode, out)
        held = 100 * s["held_steps"] / max(s["steps"], 1)
        jumps = f"{s['action_jump_mean']:.3f}/{s['action_jump_max']:.3f}" if s["action_jump_mean"] is not None else "-"
        success = format_success(s["successes"], s["episodes"]) if s["episodes"] else "no episode finished"
        rows.append(
            f"| {euler_steps} | {mode} | {success} | {held:.1f} | {s['commands_hz'] or 0:.1f} | {jumps} |"
        )
    return (
        f"`{args.robot_task}` at {args.fps} Hz from seed {args.seed}, {args.duration:.0f} s per run (episodes one after "
        "another with fetch_sim's reset pause; solved starts are drawn again). Held steps: control periods without a command (the exposed stall). "
        "Action jump: the largest change of a command over one step (max norm, actions in [-1, 1]).\n\n"
        + "\n".join(rows)
    )


def add_rollout_args(sub) -> None:
    p = sub.add_parser("rollout", help="lerobot-rollout on the simulated robot: sync vs the RTC engine with each inpainting")
    p.add_argument("--policy.path", dest="policy_path", required=True, help="a CT-VAM checkpoint trained on the Fetch suite")
    p.add_argument("--robot.task", dest="robot_task", default="reach", help="the Fetch task the simulated robot runs")
    p.add_argument("--task", default="reach the red target", help="the task sentence given to the policy")
    p.add_argument("--fps", type=int, default=25, help="the control rate (Fetch's is 25 Hz)")
    p.add_argument("--num_inference_steps", type=int, nargs="+", default=[8, 64], help="Euler steps: more is slower")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per run")
    p.add_argument("--seed", type=int, default=1000, help="first episode's seed (beyond the recorded ones)")
    p.add_argument("--image_size", type=int, default=96, help="camera frames, as the policy was trained on")
    p.add_argument("--output_dir", default="outputs/bench", help="runs go to OUTPUT_DIR/rollout")
