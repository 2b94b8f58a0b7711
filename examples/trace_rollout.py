"""`lerobot-rollout` on fetch_sim with every chunk and every command logged: how LeRobot's RTC engine chains
CT-VAM's chunks, and what the robot then executes.

    MUJOCO_GL=egl python examples/trace_rollout.py --trace=outputs/trace.json -- \
        --robot.type=fetch_sim --robot.task=push --robot.fps=10 --robot.real_time=true \
        --policy.path=CHECKPOINT --policy.simulated_latency_s=0.15 --policy.inpainting=fci \
        --inference.type=rtc --task="push the block to the red target" --fps=10 --duration=120 \
        --device=cpu --return_to_initial_position=false

Everything after ``--`` is lerobot-rollout's command line; it runs in this process, with
`CTVAMPolicy.predict_action_chunk` and fetch_sim's step wrapped to log (wall time, inference delay, leftover,
chunk) and (wall time, command, held). Printed at the end: the delays the engine passed, how many actions the
robot executed between two chunks, the mean speed in the plane (|(x, y)| of the normalised actions) at each
position of the chunks, and that of the executed commands.
"""

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from lerobot.scripts.lerobot_rollout import main as rollout_main

from lerobot_ctvam.envs.fetch_sim import FetchSim
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def traced(events: list, clock) -> None:
    """Wrap the policy's chunk call and the simulated robot's step so that each appends an event."""
    predict, step = CTVAMPolicy.predict_action_chunk, FetchSim._step

    def predict_logged(self, batch, noise=None, inference_delay=None, prev_chunk_left_over=None, **kwargs):
        start = clock()
        chunk = predict(self, batch, noise=noise, inference_delay=inference_delay, prev_chunk_left_over=prev_chunk_left_over, **kwargs)
        leftover = None if prev_chunk_left_over is None else prev_chunk_left_over.reshape(-1, chunk.shape[-1]).tolist()
        events.append({"kind": "chunk", "start": start, "end": clock(), "delay": inference_delay, "leftover": leftover, "chunk": chunk[0].tolist()})
        return chunk

    def step_logged(self, command, held):
        events.append({"kind": "step", "t": clock(), "held": bool(held), "command": np.asarray(command).tolist()})
        return step(self, command, held)

    CTVAMPolicy.predict_action_chunk, FetchSim._step = predict_logged, step_logged


def summary(events: list) -> str:
    chunks = [e for e in events if e["kind"] == "chunk"]
    steps = [e for e in events if e["kind"] == "step"]
    # Commands sent between the starts of two consecutive chunk calls: what one chunk contributed.
    starts = np.array([c["start"] for c in chunks])
    per_chunk = Counter(np.histogram([s["t"] for s in steps], bins=np.append(starts, np.inf))[0][:-1].tolist())
    joined = np.array([c["chunk"] for c in chunks if c["leftover"] is not None])
    executed = np.array([s["command"] for s in steps if not s["held"]])
    return "\n".join([
        f"chunks: {len(chunks)}; inference_delay passed: {dict(Counter(c['delay'] for c in chunks))}",
        f"commands between two chunk calls: {dict(sorted(per_chunk.items()))}",
        "mean |(x, y)| at chunk positions 0..H-1 (chunks joined to a leftover): "
        + " ".join(f"{v:.2f}" for v in np.linalg.norm(joined[:, :, :2], axis=2).mean(0)),
        f"mean |(x, y)| of the executed commands: {np.linalg.norm(executed[:, :2], axis=1).mean():.3f} "
        f"({len(executed)} commands, {sum(s['held'] for s in steps)} held steps)",
    ])  # fmt: skip


def main() -> None:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trace", type=Path, required=True, help="where the events go (JSON)")
    args = parser.parse_args(argv[:split])
    events: list = []
    t0 = time.perf_counter()
    traced(events, lambda: time.perf_counter() - t0)
    sys.argv = ["lerobot-rollout", *argv[split + 1 :]]
    try:
        rollout_main()
    finally:
        args.trace.parent.mkdir(parents=True, exist_ok=True)
        args.trace.write_text(json.dumps(events))
        print(summary(events))


if __name__ == "__main__":
    main()
