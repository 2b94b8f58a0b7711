"""``ctvam-eval-async``: LeRobot sim rollouts through `AsyncChunkQueue` on a real-time control clock.

Takes lerobot-eval's arguments (``--policy.path``, ``--env.*``, ``--eval.*``, ``--seed``, ``--output_dir``)
plus the execution settings below, and runs every task once per mode on the same seeds:

    ctvam-eval-async --policy.path=outputs/train/x/checkpoints/last/pretrained_model \
        --env.type=fetch --env.task=reach,push --eval.n_episodes=10 --eval.batch_size=1 \
        --control_period_s=0.04 --overlap=4 --modes='[sync,async,hard,fci,rtc]'

The env advances one action per control period dt; when no action is ready the loop waits, as a robot
would, and the wait is the exposed stall S. Per episode, T = N_actions dt + S (the real-time-equivalent
duration; sim and rendering time beyond dt is excluded from both terms and reported as `overrun_s`).
Writes ``eval_async_info.json``, one action-trace PNG per task (first episode, every mode) and that
episode's rollout videos under ``--output_dir``; prints the table.
"""

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from pprint import pformat

import numpy as np
from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.envs import (
    close_envs,
    make_env,
    make_env_pre_post_processors,
    prepare_canonical_observation,
    preprocess_observation,
)
from lerobot.policies import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.io_utils import write_video
from lerobot.utils.random_utils import set_seed
from lerobot.utils.utils import init_logging
from tqdm import tqdm

from lerobot_ctvam.runtime.async_queue import MODES, AsyncChunkQueue, ControlClock, chunk_length
from lerobot_ctvam.bench.action_traces import ActionTrace, plot_action_traces
from lerobot_ctvam.envs.quiet import quiet_video_encoders
from lerobot_ctvam.stats import wilson_interval

PLOTTED_MODES = ("sync", "async", "fci")  # the action-trace figure: the two anchors and FCI


@dataclass
class AsyncEvalConfig(EvalPipelineConfig):
    # Control period dt in seconds (0.04 = 25 Hz, Fetch's rate).
    control_period_s: float = 0.04
    # Execution modes to compare, each on the same seeds: sync, async (no inpainting), and the joins trained
    # (a checkpoint trained with rtc_training_max_delay > 0), fci, hard, rtc.
    modes: list[str] = field(default_factory=lambda: ["sync", "async", "hard", "fci", "rtc"])
    # K_ov: actions left in the plan when the next inference starts (async modes).
    overlap: int = 4
    # Set K_ov = ceil(L / dt) from the measured latency L, within [overlap_min, overlap_max].
    adaptive_overlap: bool = False
    overlap_min: int = 1
    # None: H // 2.
    overlap_max: int | None = None

    def __post_init__(self):
        super().__post_init__()
        unknown = [m for m in self.modes if m not in MODES]
        if unknown:
            raise ValueError(f"Unknown modes {unknown}; choose from {list(MODES)}.")
        if self.control_period_s <= 0:
            raise ValueError(f"control_period_s must be positive, got {self.control_period_s}.")


@dataclass
class EpisodeResult:
    success: bool
    n_actions: int
    stall_s: float  # S: all waits for an action
    cold_start_s: float  # the first chunk's wait (part of S)
    overrun_s: float  # loop time beyond dt (sim, rendering): in neither term of T
    latencies_s: list[float]  # every inference that finished before the episode's last action
    overlaps: list[int]  # K_ov of each of those chunks (0 for the cold start and in sync)
    inference_calls: int  # started before the episode's last action, in flight included
    switch_jumps: list[float]  # ||a_t - a_{t-1}|| where a_t is the first action of a new chunk
    inside_jumps: list[float]  # ||a_t - a_{t-1}|| within a chunk
    trace: ActionTrace


def _successes(info: dict, n_envs: int) -> list[bool]:
    """Per-env success of this step, from the vector env's final_info or info (as lerobot-eval reads it)."""
    source = info.get("final_info", info)
    if isinstance(source, dict):
        flags = source.get("is_success", [False] * n_envs)
        return [bool(f) for f in np.broadcast_to(np.asarray(flags), (n_envs,))]
    return [bool(isinstance(item, dict) and item.get("is_success", False)) for item in source]


def _task_strings(env) -> list[str]:
    for attribute in ("task_description", "task"):
        try:
            return list(env.call(attribute))
        except (AttributeError, NotImplementedError):
            continue
    return [""] * env.num_envs


def _observation_batch(env, observation: dict) -> dict:
    """The policy-side batch of a vector env's observation with its task strings, as lerobot-eval makes it
    (LeRobot's sim envs already give LeRobot keys)."""
    canonical = env.metadata.get("canonical_observations", False)
    batch = (prepare_canonical_observation if canonical else preprocess_observation)(observation)
    batch["task"] = _task_strings(env)
    return batch


def rollout(env, queue: AsyncChunkQueue, processors: tuple, control_period_s: float, seeds, frames: list | None):
    """Run one batch of episodes on the control clock; returns one EpisodeResult per env."""
    env_pre, env_post, pre = processors
    queue.reset()
    clock = ControlClock(control_period_s)
    observation, _ = env.reset(seed=seeds)
    if frames is not None:
        frames.append(env.call("render")[0])
    max_steps = env.call("_max_episode_steps")[0]
    n = env.num_envs
    actions, successes, overruns = [], [], []
    done = np.zeros(n, dtype=bool)
    last_step = np.full(n, max_steps - 1)
    step = 0
    while not done.all() and step < max_steps:
        clock.start_step()
        batch = pre(env_pre(_observation_batch(env, observation)))
        action = queue.select_action(batch)
        action = env_post({ACTION: action})[ACTION].to("cpu").numpy()
        observation, _, terminated, truncated, info = env.step(action)
        if frames is not None:
            frames.append(env.call("render")[0])
        clock.end_step(queue.executed[-1].wait_s)
        actions.append(action)
        successes.append(_successes(info, n))
        overruns.append(clock.overrun_s)
        newly_done = (terminated | truncated) & ~done
        last_step[newly_done] = step
        done |= newly_done
        step += 1
    # The episode of env b is its steps 0 .. last_step[b]; the batch ran on for the others.
    actions = np.stack(actions)  # (steps, B, d_a)
    chunk_ids = np.array([s.chunk_id for s in queue.executed])
    waits = np.array([s.wait_s for s in queue.executed])
    results = []
    for b in range(n):
        count = int(min(last_step[b], step - 1)) + 1
        a = actions[:count, b]
        jumps = np.linalg.norm(np.diff(a, axis=0), axis=1)
        switch = np.diff(chunk_ids[:count]) != 0
        results.append(
            EpisodeResult(
                success=any(s[b] for s in successes[:count]),
                n_actions=count,
                stall_s=float(waits[:count].sum()),
                cold_start_s=float(waits[0]),
                overrun_s=float(overruns[count - 1]),
                latencies_s=[c.latency_s for c in queue.chunks if c.start_step < count],
                overlaps=[c.overlap for c in queue.chunks if c.start_step < count],
                inference_calls=sum(s < count for s in queue.inference_starts),
                switch_jumps=jumps[switch].tolist(),
                inside_jumps=jumps[~switch].tolist(),
                trace=ActionTrace(a, chunk_ids[:count], waits[:count]),
            )
        )
    return results


def summarize(episodes: list[EpisodeResult], control_period_s: float) -> dict:
    """Means over episodes of the real-time-equivalent metrics; latency and jump statistics pooled."""
    n_actions = np.array([e.n_actions for e in episodes])
    stall = np.array([e.stall_s for e in episodes])
    duration = n_actions * control_period_s + stall
    latencies = np.concatenate([e.latencies_s for e in episodes])
    switch = np.concatenate([e.switch_jumps for e in episodes])
    inside = np.concatenate([e.inside_jumps for e in episodes])
    n_success = sum(e.success for e in episodes)
    ci_low, ci_high = wilson_interval(n_success, len(episodes))

    def stats(x: np.ndarray, reduce) -> float | None:
        return float(reduce(x)) if len(x) else None

    return {
        "n_episodes": len(episodes),
        "pc_success": 100.0 * n_success / len(episodes),
        "pc_success_ci_low": 100.0 * ci_low,
        "pc_success_ci_high": 100.0 * ci_high,
        "n_actions": float(n_actions.mean()),
        "T_s": float(duration.mean()),
        "stall_s": float(stall.mean()),
        "stall_after_first_s": float(np.mean([e.stall_s - e.cold_start_s for e in episodes])),
        "effective_hz": float(n_actions.sum() / duration.sum()),  # pooled: all actions over all time
        "inference_calls": float(np.mean([e.inference_calls for e in episodes])),
        "latency_mean_s": stats(latencies, np.mean),
        "latency_p95_s": stats(latencies, lambda x: np.percentile(x, 95)),
        "switch_jump_mean": stats(switch, np.mean),
        "switch_jump_max": stats(switch, np.max),
        "inside_jump_mean": stats(inside, np.mean),
        "inside_jump_max": stats(inside, np.max),
        "overrun_s": float(np.mean([e.overrun_s for e in episodes])),
    }


COLUMNS = [  # (header, key, scale, format)
    ("success %", "pc_success", 1, "{:.1f}"),
    ("95% CI", ("pc_success_ci_low", "pc_success_ci_high"), 1, "{:.1f}"),
    ("episodes", "n_episodes", 1, "{:d}"),
    ("N", "n_actions", 1, "{:.1f}"),
    ("T s", "T_s", 1, "{:.3f}"),
    ("S ms", "stall_s", 1e3, "{:.1f}"),
    ("S-L0 ms", "stall_after_first_s", 1e3, "{:.1f}"),
    ("f_eff Hz", "effective_hz", 1, "{:.2f}"),
    ("calls", "inference_calls", 1, "{:.1f}"),
    ("L ms", "latency_mean_s", 1e3, "{:.1f}"),
    ("L p95 ms", "latency_p95_s", 1e3, "{:.1f}"),
    ("jump@switch mean/max", ("switch_jump_mean", "switch_jump_max"), 1, "{:.3f}"),
    ("jump inside mean/max", ("inside_jump_mean", "inside_jump_max"), 1, "{:.3f}"),
    ("overrun ms", "overrun_s", 1e3, "{:.1f}"),
]


SUCCESS_RULE = (
    "success: episodes that reached is_success, with the Wilson 95% interval. The Fetch suite draws a start "
    "that is already solved again (FetchEnv.reset), so every counted episode needed the policy to act."
)


def format_table(results: dict[str, dict[str, dict]]) -> str:
    """Markdown table, one row per (task, mode)."""

    def cell(row: dict, key, scale, fmt) -> str:
        keys = key if isinstance(key, tuple) else (key,)
        values = [row[k] for k in keys]
        return "/".join("-" if v is None else fmt.format(v * scale) for v in values)

    header = ["task", "mode", *(c[0] for c in COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for task, modes in results.items():
        for mode, row in modes.items():
            lines.append("| " + " | ".join([task, mode, *(cell(row, *c[1:]) for c in COLUMNS)]) + " |")
    return "\n".join(lines)


def _warm_up(policy, env, processors) -> None:
    """One untimed inference so that lazy initialisation does not land in the first episode's latency."""
    env_pre, _, pre = processors
    observation, _ = env.reset(seed=0)
    policy.predict_action_chunk(pre(env_pre(_observation_batch(env, observation))))
    policy.reset()


def load_policy(cfg: AsyncEvalConfig):
    """The policy and its processors as lerobot-eval makes them: (policy, (env_pre, env_post, pre), post)."""
    policy = make_policy(cfg=cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg.policy,
        pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={
            "device_processor": {"device": str(policy.config.device)},
            "rename_observations_processor": {"rename_map": cfg.rename_map},
        },
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    return policy, (env_pre, env_post, preprocessor), postprocessor


def evaluate_mode(cfg: AsyncEvalConfig, env, policy, processors, postprocessor, mode: str, film_batch, progress, name: str):
    """All episodes of one task in one mode: (episodes, (batch, its first episode's length, its frames)).
    Frames are kept for ``film_batch`` (None: every batch, and the longest first episode is kept)."""
    queue = AsyncChunkQueue(
        policy,
        mode=mode,
        overlap=cfg.overlap,
        control_period_s=cfg.control_period_s,
        adaptive_overlap=cfg.adaptive_overlap,
        overlap_bounds=(cfg.overlap_min, cfg.overlap_max or max(1, chunk_length(policy) // 2)),
        postprocessor=postprocessor,
        seed=cfg.seed,
    )
    episodes: list[EpisodeResult] = []
    film = None
    with queue:
        for batch_ix in range(-(-cfg.eval.n_episodes // cfg.eval.batch_size)):
            start = cfg.seed + batch_ix * env.num_envs if cfg.seed is not None else None
            seeds = list(range(start, start + env.num_envs)) if start is not None else None
            frames = [] if film_batch is None or batch_ix == film_batch else None
            batch = rollout(env, queue, processors, cfg.control_period_s, seeds, frames)
            if frames is not None and (film is None or batch[0].n_actions > film[1]):
                film = (batch_ix, batch[0].n_actions, frames)
            episodes += batch
            progress.update()
            progress.set_postfix(task=name, mode=mode, success=f"{np.mean([e.success for e in episodes]):.0%}")
    return episodes[: cfg.eval.n_episodes], film


@parser.wrap()
def eval_async_main(cfg: AsyncEvalConfig) -> dict:
    logging.info(pformat(asdict(cfg)))
    set_seed(cfg.seed)
    output_dir = Path(cfg.output_dir)
    (output_dir / "videos").mkdir(parents=True, exist_ok=True)

    envs = make_env(cfg.env, n_envs=cfg.eval.batch_size, use_async_envs=cfg.eval.use_async_envs)
    policy, processors, postprocessor = load_policy(cfg)
    tasks = [(suite, task_id, env) for suite, by_id in envs.items() for task_id, env in by_id.items()]
    results: dict[str, dict[str, dict]] = {}
    per_episode: dict[str, dict[str, list]] = {}
    _warm_up(policy, tasks[0][2], processors)
    n_batches = -(-cfg.eval.n_episodes // cfg.eval.batch_size)
    progress = tqdm(total=len(tasks) * len(cfg.modes) * n_batches, desc="ctvam-eval-async")
    try:
        for suite, task_id, env in tasks:
            name = f"{suite}_{task_id}" if len(envs[suite]) > 1 else suite
            traces = {}
            shown = None  # batch whose first episode is plotted and filmed: the longest one of the first mode
            for mode in cfg.modes:
                episodes, (shown, n_actions, frames) = evaluate_mode(
                    cfg, env, policy, processors, postprocessor, mode, shown, progress, name
                )
                write_video(
                    str(output_dir / "videos" / f"{name}_{mode}_episode_{shown * env.num_envs}.mp4"),
                    frames[: n_actions + 1],
                    env.unwrapped.metadata["render_fps"],
                )
                traces[mode] = episodes[shown * env.num_envs].trace
                results.setdefault(name, {})[mode] = summarize(episodes, cfg.control_period_s)
                per_episode.setdefault(name, {})[mode] = [
                    {k: v for k, v in asdict(e).items() if k != "trace"} for e in episodes
                ]
            plotted = {m: traces[m] for m in PLOTTED_MODES if m in traces} or traces
            plot_action_traces(
                plotted,
                cfg.control_period_s,
                output_dir / f"actions_{name}.png",
                title=f"{name}, episode {shown * env.num_envs}: executed actions "
                f"(dt = {cfg.control_period_s * 1000:.0f} ms, K_ov = {cfg.overlap})",
            )
    finally:
        progress.close()
        close_envs(envs)

    info = {
        "control_period_s": cfg.control_period_s,
        "overlap": cfg.overlap,
        "adaptive_overlap": cfg.adaptive_overlap,
        "policy": str(cfg.policy.pretrained_path),
        "results": results,
        "per_episode": per_episode,
    }
    (output_dir / "eval_async_info.json").write_text(json.dumps(info, indent=2))
    print(format_table(results))
    print(SUCCESS_RULE)
    print(f"Wrote {output_dir / 'eval_async_info.json'}")
    return info


def main():
    init_logging()
    quiet_video_encoders()
    register_third_party_plugins()
    eval_async_main()


if __name__ == "__main__":
    main()
