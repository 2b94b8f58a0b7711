"""`ctvam-bench`: inference latency, FLOPs and training throughput of CT-VAM against LeRobot's policies.

    ctvam-bench latency            # per-chunk latency (median, p95), FLOPs, GFLOP/s vs the matmul peak
    ctvam-bench train-throughput   # samples/s of forward + backward + AdamW step
    ctvam-bench success --dataset.root=DIR    # Fetch success at an equal budget: CT-VAM, diffusion, ACT
    ctvam-bench ablations --dataset.root=DIR  # the paper's ablations on the same budget
    ctvam-bench recipes --dataset.root=DIR    # the main job's recipe from pixels alone, one change a row
    ctvam-bench curve --train_dir=DIR --train_log=LOG  # success of every checkpoint against training minutes
    ctvam-bench delays --policy.path=DIR    # success against the inference delay, per join and runtime
    ctvam-bench perception --policy.path=DIR --dataset.root=DIR  # the perception head's error per target dimension
    ctvam-bench int8-check --policy.path=DIR  # Fetch success with int8 OpenVINO graphs against fp32 (auto reads it)

Latency and throughput give every policy the same LIBERO-shaped inputs (two RGB cameras, 8-D state,
7-D action); success, ablations and recipes train on a recorded Fetch dataset, one draw per training
seed, and evaluate every draw on validation and test seeds (see bench/budget.py). All use
random initial weights (no pretrained weight can be downloaded here). Each table is printed and
written, with the command and the machine it ran on, to OUTPUT_DIR/<bench>/table.md (plots in its
img/); ``--docs=docs/benchmarks.md`` also replaces the bench's section there (between markers) and
copies the plots next to it.
"""

import argparse
import shlex
import sys
from pathlib import Path

from tqdm import tqdm

from lerobot_ctvam.bench import budget as bench_budget
from lerobot_ctvam.bench import delays
from lerobot_ctvam.bench.int8_check import add_int8_check_args, bench_int8_check
from lerobot_ctvam.bench import learning_curve, perception
from lerobot_ctvam.bench.latency import bench_latency, bench_train_throughput
from lerobot_ctvam.bench.plots import plot_success, plot_success_against_minutes
from lerobot_ctvam.bench.publish import publish


def bench_equal_budget(args, entries: dict[str, bench_budget.Entry], title: str, name: str, out: Path) -> str:
    """Train and evaluate every draw of every entry (runs under ``out``); the table, with a plot per seed set
    ``out/img/<name>_<seed set>.png``."""
    budget = bench_budget.Budget(
        dataset_repo_id=args.dataset_repo_id, dataset_root=Path(args.dataset_root).resolve(), steps=args.steps,
        batch_size=args.batch_size, tasks=args.tasks, n_episodes=args.n_episodes, seeds=tuple(args.seeds),
        eval_seeds={"validation": args.validation_seed, "test": args.test_seed}, minutes=args.minutes,
    )
    chosen = {name: entries[name] for name in args.only} if args.only else entries
    bin_dir = Path(sys.executable).parent  # lerobot-train and lerobot-eval of this environment
    probes = tqdm(chosen.items(), desc=f"{args.bench}: timing probes", unit="run", disable=args.minutes is None)
    steps = {name: bench_budget.plan_steps(name, entry, budget, out, bin_dir) for name, entry in probes}
    with tqdm(total=len(chosen) * len(budget.seeds), desc=args.bench, unit="draw") as progress:
        rows = [bench_budget.train_and_eval(name, entry, budget, steps[name], out, bin_dir, progress) for name, entry in chosen.items()]
    text = bench_budget.table(rows, budget)
    for seed_set in budget.eval_seeds:
        plot = out / "img" / f"{name}_{seed_set}.png"
        plot_success(rows, args.tasks.split(","), seed_set, args.n_episodes, plot, f"{title}, {seed_set} seeds")
        text += f"\n\n![{title}, {seed_set} seeds](img/{plot.name})"
    curves = [row for row in rows if "curve" in row]
    if curves:
        plot = out / "img" / f"{name}_against_minutes.png"
        plot_success_against_minutes(curves, args.tasks.split(","), args.n_episodes, plot, f"{title}: test success against training minutes")
        text += f"\n\n![{title}: test success against training minutes](img/{plot.name})"
    return text


def add_budget_args(sub, name: str, entries: dict, help: str) -> None:
    p = sub.add_parser(name, help=help)
    p.add_argument("--dataset.repo_id", dest="dataset_repo_id", default="local/fetch_mt")
    p.add_argument("--dataset.root", dest="dataset_root", required=True, help="a dataset written by ctvam-record")
    p.add_argument("--tasks", default="reach,push,pick_and_place", help="Fetch tasks to evaluate")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=1000, help="the same training steps for every entry")
    length.add_argument("--minutes", type=float, help="the same wall-clock training minutes for every entry instead")
    p.add_argument("--batch_size", type=int, default=16)
    p.add_argument("--n_episodes", type=int, default=50, help="evaluation episodes per task and seed set")
    p.add_argument("--seeds", type=int, nargs="+", default=list(bench_budget.TRAINING_SEEDS),
                   help="training seeds: one training draw of every entry each")
    p.add_argument("--validation_seed", type=int, default=bench_budget.EVAL_SEEDS["validation"],
                   help="first seed of the validation set, on which recipes are chosen (beyond the recorded seeds)")
    p.add_argument("--test_seed", type=int, default=bench_budget.EVAL_SEEDS["test"],
                   help="first seed of the test set, which no choice uses: the figures to report")
    p.add_argument("--output_dir", default="outputs/bench", help=f"runs go to OUTPUT_DIR/{name}/<entry>/seed_<seed>")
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
    add_budget_args(sub, "recipes", bench_budget.RECIPES, "the main job's recipe from pixels alone against one change each")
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
    perc = sub.add_parser("perception", help="the perception head's error on a dataset's frames, per task and target dimension")
    perc.add_argument("--policy.path", dest="policy_path", required=True, help="a checkpoint trained with --policy.aux_target_key")
    perc.add_argument("--dataset.repo_id", dest="dataset_repo_id", default="local/fetch_mt")
    perc.add_argument("--dataset.root", dest="dataset_root", required=True, help="e.g. held-out episodes from ctvam-record --positions=true")
    perc.add_argument("--batch_size", type=int, default=32)
    perc.add_argument("--unit", default="cm", help="the unit the table prints in")
    perc.add_argument("--unit_scale", type=float, default=100.0, help="dataset units to --unit (ctvam-record stores metres)")
    perc.add_argument("--output_dir", default="outputs/bench", help="the table goes to OUTPUT_DIR/perception/table.md")
    delays.add_delays_args(sub)
    add_int8_check_args(sub)
    for p in (lat, thr, *(sub.choices[n] for n in ("success", "ablations", "recipes", "delays", "int8-check")), perc):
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
    elif args.bench == "delays":
        table = delays.bench_delays(args)
    elif args.bench == "int8-check":
        table = bench_int8_check(args, out)
    elif args.bench == "perception":
        errors = perception.perception_errors(args.policy_path, args.dataset_repo_id, args.dataset_root, args.batch_size)
        table = perception.table(errors, args.unit_scale, args.unit)
    elif args.bench == "success":
        budget = "an equal wall-clock training budget" if name.endswith("_minutes") else "an equal training budget"
        table = bench_equal_budget(args, bench_budget.POLICIES, f"Fetch success at {budget}", name, out)
    elif args.bench == "ablations":
        table = bench_equal_budget(args, bench_budget.ABLATIONS, "CT-VAM ablations at an equal training budget", name, out)
    else:
        table = bench_equal_budget(args, bench_budget.RECIPES, "CT-VAM recipes at an equal training budget", name, out)
    print(table)
    written = publish(name, "ctvam-bench " + shlex.join(sys.argv[1:]), table, out, args.docs)
    print("\nwritten: " + ", ".join(map(str, written)))


if __name__ == "__main__":
    main()
