"""Success against the inference delay: ``ctvam-bench delays``.

Each cell holds a policy's inference delay at d actions, whatever the CPU, by a controlled added latency
inside the policy call: ``--policy.simulated_latency_s=(d - 1/2) / fps`` makes every `predict_action_chunk`
return (d - 1/2) control periods after it was called (the computation must fit in that), so LeRobot's
RTC engine, which passes ``inference_delay = ceil(turnaround * fps)``, measures a delay of d. The simulated
robot runs in real time by default (``--robot.real_time=true``): the actions it executes during an
inference are the d the engine expects, as long as the sim steps within a period (its held steps show
when it does not). Runtimes:

* ``rtc``: ``lerobot-rollout --robot.type=fetch_sim --inference.type=rtc`` (LeRobot's RTC engine, in-process);
* ``sync``: the same with ``--inference.type=sync`` (each chunk whole, then wait: the reference);
* ``eval_async``: ``ctvam-eval-async`` with the same added latency and K_ov = d.

Every run goes on until ``--episodes`` episodes have finished (solved starts are drawn again); its table
row gives honest success with the Wilson interval, held steps (periods without a command: the exposed
stall), commands per second and the action jump (the largest change of a command over one step).
"""

import json
import sys
from pathlib import Path

from tqdm import tqdm

from lerobot_ctvam.bench.budget import run_logged
from lerobot_ctvam.bench.plots import plot_success_against_delay
from lerobot_ctvam.envs.fetch_spec import EPISODE_LENGTH, TASK_DESCRIPTIONS
from lerobot_ctvam.stats import format_success

RUNTIMES = ("rtc", "sync", "eval_async")
RESET_PAUSE_S = 0.5


def added_latency_s(delay: int, fps: int) -> float:
    return (delay - 0.5) / fps


def run_cell(args, runtime: str, join: str, delay: int, out: Path) -> dict:
    """One (runtime, join, delay) run on the simulated robot; its summary (episodes, successes, ...)."""
    name = f"{args.robot_task}_{runtime}_{join}_d{delay}" + ("" if args.real_time else "_robot_time")
    results = out / f"{name}.json"
    if results.exists():  # resumable
        return cell_figures(json.loads(results.read_text())["summary"])
    latency = added_latency_s(delay, args.fps)
    bin_dir = Path(sys.executable).parent
    if runtime == "eval_async":
        eval_dir = out / name
        run_logged(
            [
                str(bin_dir / "ctvam-eval-async"), f"--policy.path={args.policy_path}",
                f"--policy.simulated_latency_s={latency}", "--env.type=fetch", f"--env.task={args.robot_task}",
                f"--eval.n_episodes={args.episodes}", "--eval.batch_size=1", f"--modes=[{'async' if join == 'none' else join}]",
                f"--control_period_s={1 / args.fps}", f"--overlap={delay}", f"--seed={args.seed}", f"--output_dir={eval_dir}",
            ],
            out / f"{name}.log",
        )  # fmt: skip
        (row,) = json.loads((eval_dir / "eval_async_info.json").read_text())["results"][args.robot_task].values()
        results.write_text(json.dumps({"summary": row}, indent=2))
        return cell_figures(row)
    # Episodes of up to EPISODE_LENGTH periods, the reset pause between them, and the warm-up beside.
    duration = args.episodes * (EPISODE_LENGTH / args.fps + RESET_PAUSE_S) * 1.15 + 10
    run_logged(
        [
            str(bin_dir / "lerobot-rollout"), "--robot.type=fetch_sim", f"--robot.task={args.robot_task}",
            f"--robot.seed={args.seed}", f"--robot.fps={args.fps}", f"--robot.image_size={args.image_size}",
            f"--robot.real_time={str(args.real_time).lower()}", f"--robot.reset_pause_s={RESET_PAUSE_S}",
            f"--robot.results_path={results}",
            f"--policy.path={args.policy_path}", f"--policy.simulated_latency_s={latency}",
            *([f"--policy.inpainting={join}"] if runtime == "rtc" else []),
            f"--inference.type={'sync' if runtime == 'sync' else 'rtc'}", f"--task={TASK_DESCRIPTIONS[args.robot_task]}",
            f"--fps={args.fps}", f"--duration={duration:.0f}", "--device=cpu", "--return_to_initial_position=false",
            "--play_sounds=false",
        ],
        out / f"{name}.log",
    )  # fmt: skip
    return cell_figures(json.loads(results.read_text())["summary"])


def cell_figures(summary: dict) -> dict:
    """One row's figures from fetch_sim's summary or from a ctvam-eval-async result (its stall S over T as
    the held share, its effective rate, its jumps at the chunk switches)."""
    if "n_episodes" in summary:  # ctvam-eval-async
        return {
            "episodes": summary["n_episodes"], "successes": round(summary["pc_success"] * summary["n_episodes"] / 100),
            "held_pct": 100 * summary["stall_s"] / summary["T_s"], "commands_hz": summary["effective_hz"],
            "jump_mean": summary["switch_jump_mean"], "jump_max": summary["switch_jump_max"],
        }  # fmt: skip
    return {
        "episodes": summary["episodes"], "successes": summary["successes"],
        "held_pct": 100 * summary["held_steps"] / max(summary["steps"], 1), "commands_hz": summary["commands_hz"],
        "jump_mean": summary["action_jump_mean"], "jump_max": summary["action_jump_max"],
    }  # fmt: skip


def bench_delays(args) -> str:
    out = Path(args.output_dir) / "delays"
    out.mkdir(parents=True, exist_ok=True)
    cells = [(r, j, d) for r in args.runtimes for j in (["-"] if r == "sync" else args.joins) for d in args.delays]
    rows = [
        f"`{args.robot_task}` at {args.fps} Hz, {args.episodes} finished episodes per cell from seed {args.seed}; "
        f"checkpoint `{Path(args.policy_path).name}`. d: the inference delay in actions, held by an added latency "
        "of (d - 1/2) periods. Held steps: periods without a command (ctvam-eval-async: its stall S over T). Action jump: the largest change of a "
        "command over one step (max norm, commands in [-1, 1]).",
        "",
        "| runtime | join | d | success [95% CI] | held steps % | commands Hz | action jump mean/max |",
        "|---|---|---|---|---|---|---|",
    ]
    points = []
    for runtime, join, delay in tqdm(cells, desc="delays", unit="run"):
        s = run_cell(args, runtime, join, delay, out)
        hz = "-" if s["commands_hz"] is None else f"{s['commands_hz']:.1f}"
        jumps = "-" if s["jump_mean"] is None else f"{s['jump_mean']:.3f}/{s['jump_max']:.3f}"
        success = format_success(s["successes"], s["episodes"]) if s["episodes"] else "no episode finished"
        rows.append(f"| {runtime} | {join} | {delay} | {success} | {s['held_pct']:.1f} | {hz} | {jumps} |")
        points.append({"runtime": runtime, "join": join, "delay": delay, **s})
    (out / "delays.json").write_text(json.dumps(points, indent=2))
    plot = out / "img" / f"delays_{args.robot_task}.png"
    plot_success_against_delay(points, plot, f"CT-VAM on {args.robot_task}: success against the inference delay")
    return "\n".join(rows) + f"\n\n![success against delay](img/{plot.name})"


def add_delays_args(sub) -> None:
    p = sub.add_parser("delays", help="success against the inference delay, per join and runtime (simulated robot)")
    p.add_argument("--policy.path", dest="policy_path", required=True, help="a CT-VAM checkpoint trained on the Fetch suite")
    p.add_argument("--robot.task", dest="robot_task", default="push", help="the Fetch task")
    p.add_argument("--delays", type=int, nargs="+", default=[1, 2, 3, 4, 6, 8], help="inference delays d, in actions")
    p.add_argument("--joins", nargs="+", default=["none", "fci"], help="--policy.inpainting values (trained, fci, hard, rtc, none)")
    p.add_argument("--runtimes", nargs="+", choices=RUNTIMES, default=["rtc"], help="where the policy runs")
    p.add_argument("--episodes", type=int, default=30, help="finished episodes per cell")
    p.add_argument("--fps", type=int, default=25, help="the control rate (Fetch's is 25 Hz)")
    p.add_argument("--seed", type=int, default=1000, help="first episode's seed (beyond the recorded ones)")
    p.add_argument("--image_size", type=int, default=96, help="camera frames, as the policy was trained on")
    p.add_argument("--robot.real_time", dest="real_time", type=lambda v: v.lower() == "true", default=True,
                   help="fetch_sim's real_time: false leaves the sim's own stepping out of robot time (for a CPU whose sim step nears a period)")
    p.add_argument("--output_dir", default="outputs/bench", help="runs go to OUTPUT_DIR/delays")

