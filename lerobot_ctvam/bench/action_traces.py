"""Executed-action traces of one episode per execution mode, chunk switches marked (matplotlib)."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_ctvam.extras import require_extra

require_extra("fetch", "matplotlib")  # ctvam-eval-async draws these: the sims' extra brings matplotlib too
import matplotlib  # noqa: E402

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402


@dataclass
class ActionTrace:
    actions: np.ndarray  # (N, d_a) actions the env received
    chunk_ids: np.ndarray  # (N,) chunk each action came from
    waits_s: np.ndarray  # (N,) exposed stall before each action


def plot_action_traces(
    traces: dict[str, ActionTrace], control_period_s: float, path: Path, title: str, action_names: list[str] | None = None
) -> Path:
    """One panel per mode: actions over real-time-equivalent time t_n = n dt + (stall so far).

    Stalls show as flat gaps; dashed lines mark the first action of each new chunk.
    """
    fig, axes = plt.subplots(len(traces), 1, figsize=(10, 2.6 * len(traces)), sharex=True, squeeze=False)
    for ax, (mode, trace) in zip(axes[:, 0], traces.items(), strict=True):
        n = len(trace.actions)
        t = np.arange(n) * control_period_s + np.cumsum(trace.waits_s)
        names = action_names or [f"action[{i}]" for i in range(trace.actions.shape[1])]
        for dim, name in enumerate(names):
            ax.step(t, trace.actions[:, dim], where="post", label=name, lw=1.4)
        switches = np.flatnonzero(np.diff(trace.chunk_ids)) + 1
        for s in switches:
            ax.axvline(t[s], color="grey", ls="--", lw=0.8)
        stall = trace.waits_s.sum()
        ax.set_title(f"{mode}: {n} actions, {len(switches)} chunk switches, exposed stall {stall * 1000:.0f} ms", fontsize=10)
        ax.set_ylabel("action")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=len(names))
    axes[-1, 0].set_xlabel("real-time-equivalent time [s]  (N dt + exposed stall)")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
