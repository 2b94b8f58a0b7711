"""How the leftover actions of the executing chunk join the next chunk, for every caller of the sampler.

`CTVAMPolicy.predict_action_chunk` takes LeRobot's RTC arguments (``prev_chunk_left_over``,
``inference_delay``, ``execution_horizon``) from LeRobot's RTC engine (`lerobot-rollout
--inference.type=rtc`), the policy server and our `AsyncChunkQueue` alike, and `join_for` turns them
into what the Euler loop needs:

* ``trained``: the first min(K, m) actions are given clean, at their own flow time 1, to a model trained
  to continue such a prefix (``rtc_training_max_delay`` = m > 0: the training-time form of real-time
  chunking); the rest of the K actions, if any, join as in ``fci``;
* ``fci``: the first K actions are kept on the flow path (1 - tau) eps + tau Y_ov (`flow.Overlap`), so
  the new chunk starts with exactly the leftover Y_ov at tau = 1 (the paper's flow-consistent inpainting);
* ``hard``: those K actions are clamped to Y_ov at every Euler step;
* ``rtc``: LeRobot's `RTCProcessor` guidance (Black et al. 2025) pulls the predicted clean chunk toward
  the leftover with prefix weights over the execution horizon; the chunk only approaches Y_ov;
* ``none``: the leftover is ignored.

d = the inference delay LeRobot's engines pass, ceil(L * fps) for a turnaround L: while the chunk is
computed, d - 1 or d actions execute, depending on where L falls between the control ticks. K = the
leftover actions sure to run meanwhile, d - 1 (1 at d = 1; FCI and hard fix at least 1), at most the
leftover's length; a caller that knows the count passes it as ``pinned`` (our `AsyncChunkQueue` does). Pinning an action that does not run makes the
engine execute it from the new chunk, and the next chunk, requested at once, pins the old plan again: with
LeRobot's default queue threshold the engine replans back to back, and every join that pinned d actions
kept replaying the start of an old plan (docs/deploy.md, "Why FCI stalled at a delay of 2").
Everything is in the policy's normalised action space.
"""

import numbers
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from torch import Tensor

from lerobot_ctvam.sampling.flow import Overlap, VelocityFn

Inpainting = Literal["trained", "fci", "hard", "rtc", "none"]
INPAINTING_MODES: tuple[Inpainting, ...] = ("trained", "fci", "hard", "rtc", "none")
# Normalised actions lie in [-1, 1] (MIN_MAX; sampled chunks overshoot a little): a leftover far outside was
# not made by this policy, or was passed after its postprocessor.
LEFTOVER_RANGE = 3.0


def batched_leftover(prev_chunk_left_over: Tensor, batch_size: int, chunk_size: int) -> Tensor:
    """(T, d_a) or (B, T, d_a) -> (B, min(T, H), d_a): LeRobot's engines pass their RTC execution horizon,
    which may be longer than the chunk; rows past H cannot join it."""
    prev = prev_chunk_left_over[None] if prev_chunk_left_over.dim() == 2 else prev_chunk_left_over
    if prev.dim() != 3 or prev.shape[0] not in (1, batch_size):
        raise ValueError(
            f"prev_chunk_left_over has shape {tuple(prev_chunk_left_over.shape)}; expected (T, action_dim) or "
            f"(B={batch_size}, T, action_dim)."
        )
    return prev[:, :chunk_size].expand(batch_size, -1, -1)


@dataclass
class Join:
    """What the Euler loop applies: a clean prefix at flow time 1, an overlap put back after every step,
    and/or a guided velocity."""

    overlap: Overlap | None = None
    guidance: Callable[[VelocityFn], VelocityFn] | None = None
    prefix: Tensor | None = None  # (B, d, d_a)


def rtc_guidance(processor: RTCProcessor, leftover: Tensor, inference_delay: int, execution_horizon: int | None):
    """LeRobot's RTC guidance around our velocity field.

    LeRobot's flow time runs from 1 (noise) to 0 (data) with v = noise - data; ours runs from 0 to 1 with
    v = data - noise. So its time is 1 - tau and its velocity is minus ours, and its estimate of the clean
    chunk x_t - time v equals ours, A_tau + (1 - tau) v.
    """

    def guide(velocity: VelocityFn) -> VelocityFn:
        def guided(a: Tensor, tau: Tensor) -> Tensor:
            def lerobot_velocity(x: Tensor) -> Tensor:
                with torch.no_grad():  # RTC's correction is taken with v held fixed, as LeRobot's policies do
                    return -velocity(x, tau)

            time = 1.0 - float(tau[0])
            return -processor.denoise_step(a, leftover, inference_delay, time, lerobot_velocity, execution_horizon)

        return guided

    return guide


def checked_delay(inference_delay, chunk_size: int) -> int | None:
    """``inference_delay`` as an int in [0, H), or a clear error naming it. A delay of H or more (a turnaround
    spike: LeRobot's engines estimate the delay from the last turnarounds) keeps H - 1 actions, with a warning."""
    if inference_delay is None:
        return None
    if isinstance(inference_delay, bool) or not isinstance(inference_delay, numbers.Integral):
        raise TypeError(f"inference_delay must be an int (actions), got {inference_delay!r}.")
    if inference_delay < 0:
        raise ValueError(f"inference_delay must be >= 0 (actions), got {inference_delay}.")
    if inference_delay >= chunk_size:
        warnings.warn(
            f"inference_delay={inference_delay} reaches the chunk of H = {chunk_size} actions: every action of the new "
            f"chunk is already in the past; joining as for {chunk_size - 1}. Train a longer --policy.chunk_size for "
            "this latency.",
            stacklevel=3,
        )
        return chunk_size - 1
    return int(inference_delay)


def checked_leftover(prev_chunk_left_over, action_dim: int) -> Tensor:
    """``prev_chunk_left_over`` as a finite tensor of this action size, or a clear error naming it."""
    if not isinstance(prev_chunk_left_over, Tensor):
        raise TypeError(
            f"prev_chunk_left_over must be a torch.Tensor of normalised actions, got {type(prev_chunk_left_over).__name__}."
        )
    if prev_chunk_left_over.shape[-1:] != (action_dim,):
        raise ValueError(
            f"prev_chunk_left_over has shape {tuple(prev_chunk_left_over.shape)}: its last dim must be the policy's "
            f"{action_dim} action dims."
        )
    if not torch.isfinite(prev_chunk_left_over).all():
        raise ValueError("prev_chunk_left_over contains NaN or inf.")
    if prev_chunk_left_over.numel() and prev_chunk_left_over.abs().max() > LEFTOVER_RANGE:
        warnings.warn(
            f"prev_chunk_left_over reaches |a| = {prev_chunk_left_over.abs().max().item():.3g}, far outside the "
            "normalised action range [-1, 1]: pass the executing chunk's actions as the policy returned them, "
            "before the postprocessor.",
            stacklevel=3,
        )
    return prev_chunk_left_over


def sure_to_run(inference_delay: int) -> int:
    """The leftover actions certain to execute while a chunk is computed, from LeRobot's inference delay
    d = ceil(L * fps): d - 1 from d = 2 on; at d = 1 the one action about to run."""
    return max(inference_delay - 1, min(inference_delay, 1))


def join_for(
    mode: Inpainting,
    prev_chunk_left_over: Tensor | None,
    noise: Tensor,
    inference_delay: int | None,
    execution_horizon: int | None,
    rtc_processor: RTCProcessor,
    trained_max_delay: int = 0,
    pinned: int | None = None,
) -> Join:
    """The join of ``prev_chunk_left_over`` into a chunk sampled from ``noise`` (B, H, d_a).
    trained_max_delay: the checkpoint's ``rtc_training_max_delay`` (how long a clean prefix it learned).
    pinned: how many leading leftover actions execute while the chunk is computed, where the caller knows
    it exactly; None: `sure_to_run(inference_delay)` (the whole leftover if no delay is given)."""
    if mode not in INPAINTING_MODES:
        raise ValueError(f"Unknown inpainting {mode!r}; choose from {list(INPAINTING_MODES)}.")
    if mode == "trained" and trained_max_delay <= 0:
        raise ValueError(
            "inpainting='trained' needs a checkpoint trained with prefix conditioning "
            "(--policy.rtc_training_max_delay > 0); this one was not: use 'fci'."
        )
    batch_size, chunk_size, action_dim = noise.shape
    delay = checked_delay(inference_delay, chunk_size)
    if prev_chunk_left_over is None or mode == "none":
        return Join()
    leftover = checked_leftover(prev_chunk_left_over, action_dim)
    leftover = batched_leftover(leftover.to(noise.device, noise.dtype), batch_size, chunk_size)
    if leftover.shape[1] == 0:
        return Join()
    delay = leftover.shape[1] if delay is None else delay
    if mode == "rtc":
        return Join(guidance=rtc_guidance(rtc_processor, leftover, delay, execution_horizon))
    if pinned is None:
        pinned = sure_to_run(delay) if inference_delay is not None else leftover.shape[1]
    elif isinstance(pinned, bool) or not isinstance(pinned, numbers.Integral) or pinned < 0:
        raise ValueError(f"pinned must be an int >= 0 (leftover actions), got {pinned!r}.")
    k = min(max(pinned, 1), leftover.shape[1])
    if mode != "trained":
        return Join(overlap=Overlap(actions=leftover[:, :k], noise=noise[:, :k], mode=mode))
    d = min(pinned, trained_max_delay, leftover.shape[1])
    rest = Overlap(actions=leftover[:, :k], noise=noise[:, :k], mode="fci") if k > d else None
    return Join(overlap=rest, prefix=leftover[:, :d] if d else None)
