"""Plots of ctvam-bench: success per task and policy, latency per policy, learning curves."""

import textwrap
from pathlib import Path

from lerobot_ctvam.extras import require_extra

require_extra("bench", "matplotlib")
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from lerobot_ctvam.stats import wilson_interval


def _means_and_spread(draws: list[list[float]]) -> tuple[list[float], list[list[float]]]:
    """Per point, the draws' mean, and error bars from the lowest draw to the highest (matplotlib's yerr)."""
    means = [sum(d) / len(d) for d in draws]
    return means, [[m - min(d) for m, d in zip(means, draws, strict=True)], [max(d) - m for m, d in zip(means, draws, strict=True)]]


def plot_success(rows: list[dict], tasks: list[str], seed_set: str, n_episodes: int, path: Path, title: str) -> None:
    """Grouped bars on one seed set: per task and row, the mean success % over the training draws, a bar from
    the lowest draw to the highest, and a dot per draw (rows as ``budget.train_and_eval`` returns them)."""
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks) + 0.3 * len(rows), 3.6))
    for i, row in enumerate(rows):
        xs = [t + (i - (len(rows) - 1) / 2) * width for t in range(len(tasks))]
        draws = [row["success"][seed_set][task] for task in tasks]
        means, spread = _means_and_spread(draws)
        ax.bar(xs, means, width, yerr=spread, capsize=2, error_kw={"linewidth": 0.8}, alpha=0.85, label=row["label"])
        for x, d in zip(xs, draws, strict=True):
            ax.plot([x] * len(d), d, "o", markersize=2.5, color="black", alpha=0.6, zorder=3)
    ax.set_xticks(range(len(tasks)), tasks)
    n_draws = len(rows[0]["success"][seed_set][tasks[0]])
    ax.set_ylabel(f"success % on {seed_set} seeds\n(mean of {n_draws} draws, min-max; {n_episodes} episodes each)", fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, frameon=False)
    _save(fig, path)


def plot_success_against_minutes(rows: list[dict], tasks: list[str], n_episodes: int, path: Path, title: str) -> None:
    """Test-seed success (the mean over the tasks) against training minutes, one line per row through the
    draws' mean at each checkpoint, a bar from the lowest draw to the highest (rows with a ``curve``, as
    ``budget.train_and_eval`` returns them on an equal-minutes budget)."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for row in rows:
        by_checkpoint = list(zip(*row["curve"], strict=True))  # per checkpoint: one (minutes, rates) per draw
        minutes = [sum(m for m, _ in points) / len(points) for points in by_checkpoint]
        draws = [[sum(rates[t] for t in tasks) / len(tasks) for _, rates in points] for points in by_checkpoint]
        means, spread = _means_and_spread(draws)
        ax.errorbar(minutes, means, yerr=spread, marker="o", capsize=3, label=row["label"])
    n_draws = len(rows[0]["curve"])
    ax.set_xlabel("training minutes (the same machine, the same run)")
    ax.set_ylabel(f"test success %, mean of {', '.join(tasks)}\n({n_draws} draws, min-max; {n_episodes} episodes per task)", fontsize=8)
    ax.set_xlim(left=0)
    ax.set_ylim(0, 100)
    ax.set_title("\n".join(textwrap.wrap(title, 70)), fontsize=10)  # the figure is narrower than a bench's title
    ax.legend(fontsize=7, frameon=False)
    _save(fig, path)


def plot_latency(rows: list[tuple[str, float, float]], path: Path, title: str) -> None:
    """Horizontal bars of the median per-chunk latency with a line to the p95, rows (name, median ms, p95 ms)."""
    names, medians, p95s = zip(*rows, strict=True)
    fig, ax = plt.subplots(figsize=(7.5, 0.45 * len(rows) + 1.2))
    ys = range(len(rows))
    ax.barh(ys, medians, color="tab:blue", label="median")
    ax.hlines(ys, medians, p95s, color="black", linewidth=1, label="to p95")
    ax.set_yticks(ys, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("ms per action chunk (log scale)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, frameon=False, loc="lower right")
    _save(fig, path)


def _error_bars(rates: list[float], bounds: list[tuple[float, float]]) -> list[list[float]]:
    """matplotlib's yerr (below, above) from rates and their (low, high) intervals, all in %."""
    return [[r - low for r, (low, _) in zip(rates, bounds, strict=True)], [high - r for r, (_, high) in zip(rates, bounds, strict=True)]]


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_curve(points: list[dict], tasks: list[str], path: Path, title: str) -> None:
    """Success % (Wilson 95% bars) against training minutes, one line per task.

    points: ``{"minutes", "wins": {task: successes}, "n": episodes}`` per checkpoint."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    minutes = [p["minutes"] for p in points]
    for task in tasks:
        rates = [100 * p["wins"][task] / p["n"] for p in points]
        bounds = [tuple(100 * b for b in wilson_interval(p["wins"][task], p["n"])) for p in points]
        ax.errorbar(minutes, rates, yerr=_error_bars(rates, bounds), marker="o", capsize=3, label=task)
    ax.set_xlabel("training minutes (2 CPU cores)")
    ax.set_ylabel(f"success % ({points[0]['n']} episodes, 95% CI)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, frameon=False)
    _save(fig, path)


def plot_success_against_delay(points: list[dict], path: Path, title: str) -> None:
    """One line per (runtime, join): success % against the inference delay, with Wilson intervals."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for runtime, join in dict.fromkeys((p["runtime"], p["join"]) for p in points):
        line = sorted((p for p in points if (p["runtime"], p["join"]) == (runtime, join) and p["episodes"]), key=lambda p: p["delay"])
        if not line:
            continue
        x = [p["delay"] for p in line]
        rate = [100 * p["successes"] / p["episodes"] for p in line]
        low, high = zip(*(wilson_interval(p["successes"], p["episodes"]) for p in line), strict=True)
        label = runtime if join == "-" else f"{runtime}, {join}"
        ax.errorbar(x, rate, yerr=[[r - 100 * lo for r, lo in zip(rate, low)], [100 * hi - r for r, hi in zip(rate, high)]],
                    marker="o", capsize=3, label=label)  # fmt: skip
    ax.set(xlabel="inference delay d (actions)", ylabel="success % (95% Wilson interval)", title=title, ylim=(0, 100))
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
