"""Asynchronous chunk execution: the next chunk is computed while the current one's last actions run.

Schedule (chunk length H, overlap K, one action per control period dt, control steps n = 0, 1, ...):

* The first chunk is computed synchronously from the first observation (cold start) and its H actions
  form the plan: the actions still to execute, in order.
* At the step n where the plan holds K actions, inference starts on a worker thread from observation n
  with Y_ov = those K actions (normalised). They keep executing at steps n .. n+K-1.
* The new chunk's index j is the action for step n + j (a chunk starts at its observation's step, as
  in training). So when the old plan has run dry at step n + K, execution goes on at the new chunk's
  index K: nothing skipped, nothing repeated, and every chunk after the first adds H - K actions.
  With FCI (and hard inpainting) new[:K] == Y_ov exactly, so the stream is continuous across the switch;
  without inpainting ("async") new[:K] is simply dropped.
* If the new chunk is not ready when the plan runs dry, the control loop waits: that wait is the exposed
  stall, max(0, L - K dt) per chunk when the steps take dt each.
* "sync" is K = 0: the plan runs dry, then inference starts from the newest observation and its whole
  latency is exposed (LeRobot's own action queue with n_action_steps = H).

Everything inside is in the policy's normalised action space (Y_ov must be); the postprocessor, if given,
unnormalises each action on its way out.
"""

import atexit
import math
import queue
import threading
import time
import weakref
from collections import deque
from concurrent.futures import Future, wait
from dataclasses import dataclass
from typing import ClassVar

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.sampling.flow import uniform_noise
from lerobot_ctvam.sampling.inpainting import INPAINTING_MODES, Inpainting

# sync: each chunk whole, then wait; async: the next chunk computed while K_ov actions run, leftover
# ignored; then every join of the leftover that CT-VAM's sampler has (`sampling.inpainting`).
LEFTOVER_JOINS: tuple[Inpainting, ...] = tuple(m for m in INPAINTING_MODES if m != "none")
MODES: tuple[str, ...] = ("sync", "async", *LEFTOVER_JOINS)


class DaemonWorker:
    """Runs submitted calls one after another on a daemon thread: a ThreadPoolExecutor(max_workers=1)
    whose thread never holds process exit. Python joins an executor's (non-daemon) threads at exit, so an
    inference stuck in the worker kept a Ctrl-C'd process alive; a daemon thread is dropped at exit.

    `shutdown` is safe from a signal handler: it sets a flag and puts to a SimpleQueue (re-entrant), and
    the worker thread itself cancels the calls it has not started.

    At interpreter exit, a call still running gets EXIT_WAIT_S to finish: a daemon thread that comes back
    into Python while the interpreter finalises is ended by pthread_exit, which aborts the process from
    inside torch's C++ frames ("terminate called without an active exception"). One stuck longer is left."""

    EXIT_WAIT_S = 2.0
    _alive: ClassVar["weakref.WeakSet[DaemonWorker]"] = weakref.WeakSet()

    def __init__(self, name: str):
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._stopped = False
        self._running: Future | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        DaemonWorker._alive.add(self)

    @classmethod
    def _at_exit(cls) -> None:
        running = [worker._running for worker in list(cls._alive) if worker._running is not None]
        if running:
            wait(running, timeout=cls.EXIT_WAIT_S)

    def submit(self, fn, *args) -> Future:
        if self._stopped:
            raise RuntimeError("The inference worker is shut down.")
        future: Future = Future()
        self._calls.put((future, fn, args))
        return future

    def shutdown(self) -> None:
        """Start no further call; the one running (if any) finishes on its own, unwaited."""
        self._stopped = True
        self._calls.put(None)

    def _run(self) -> None:
        while (call := self._calls.get()) is not None:
            future, fn, args = call
            if self._stopped:
                future.cancel()
                continue
            if not future.set_running_or_notify_cancel():
                continue
            self._running = future
            try:
                result = fn(*args)
            except BaseException as error:  # noqa: BLE001  (handed to the caller, as an executor does)
                future.set_exception(error)
            else:
                future.set_result(result)
            finally:
                self._running = None
        while True:  # calls submitted after the stop: cancelled, never run
            try:
                call = self._calls.get_nowait()
            except queue.Empty:
                return
            if call is not None:
                call[0].cancel()


atexit.register(DaemonWorker._at_exit)


def chunk_length(policy: PreTrainedPolicy) -> int:
    """Actions per `predict_action_chunk`: ACT's and CT-VAM's `chunk_size`; Diffusion Policy and
    multi_task_dit return their `n_action_steps` (of a longer `horizon`)."""
    config = policy.config
    length = getattr(config, "chunk_size", None) or getattr(config, "n_action_steps", None)
    if not length:
        raise ValueError(f"{type(policy).__name__} has neither chunk_size nor n_action_steps: is it a chunking policy?")
    return length


@dataclass
class Chunk:
    actions: Tensor  # (B, H, d_a) normalised, as the policy returned it (cut to H)
    overlap: int  # K: how many leading actions stand for steps the previous plan still covered
    start_step: int  # control step of the observation it was computed from
    latency_s: float  # wall time of predict_action_chunk on the worker


@dataclass
class ExecutedStep:
    action: Tensor  # (B, d_a) normalised
    chunk_id: int  # index into `AsyncChunkQueue.chunks`
    index: int  # position within that chunk
    wait_s: float  # time this step waited for an inference result (exposed stall)


class AsyncChunkQueue:
    """One action per `select_action` call, with the next chunk computed in the background.

    Args:
        policy: a LeRobot chunking policy (`predict_action_chunk`). "hard" and "fci" need a CTVAMPolicy.
        mode: "sync", "async" (no inpainting), "hard" (overlap clamped to Y_ov at every Euler step),
            "fci" (overlap kept on the flow path (1 - tau) eps_ov + tau Y_ov, equal to Y_ov at tau = 1) or
            "rtc" (LeRobot's RTC guidance toward Y_ov); see `lerobot_ctvam/sampling/inpainting.py`.
        overlap: K_ov, the number of actions left when the next inference starts (async modes). With
            K_ov > H - K_ov a new plan is shorter than K_ov, and the next overlap is that whole plan.
        control_period_s: dt; used by the adaptive overlap (the caller's control clock paces the steps).
        chunk_size: H, actions used from each chunk (at most the policy's chunk); None: the policy's.
        adaptive_overlap: K_ov = ceil(L / dt), L the largest of the last few measured latencies, clamped
            to `overlap_bounds`; before the first measurement, `overlap`.
        overlap_bounds: (min, max) of the adaptive K_ov; None: (1, H // 2). K_ov <= H // 2 keeps every
            later chunk long enough to hold the next overlap.
        postprocessor: the policy's postprocessor; None returns normalised actions.
        seed: seeds the flow noise (eps_ov is the chunk noise's first K_ov rows) at every reset, for
            reproducible rollouts.
    """

    LATENCY_WINDOW = 5  # latencies the adaptive overlap looks back on
    POLL_S = 0.02  # how often a select_action waiting for a chunk checks whether close() was called
    EXIT_TIMEOUT_S = 1.0  # leaving a `with` block by an exception waits at most this for the inference

    def __init__(
        self,
        policy: PreTrainedPolicy,
        mode: str = "fci",
        overlap: int = 4,
        control_period_s: float = 0.04,
        chunk_size: int | None = None,
        adaptive_overlap: bool = False,
        overlap_bounds: tuple[int, int] | None = None,
        postprocessor=None,
        seed: int | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"Unknown mode {mode!r}; choose from {MODES}.")
        if mode in LEFTOVER_JOINS and not isinstance(policy, CTVAMPolicy):
            raise ValueError(f"Mode {mode!r} inpaints through CT-VAM's sampler; {type(policy).__name__} has none.")
        if policy.config.n_obs_steps > 1:
            # The worker sees only the observations inference starts from, so a history would skip frames.
            raise ValueError(
                f"AsyncChunkQueue runs policies with n_obs_steps=1; this one has {policy.config.n_obs_steps}. "
                "Use synchronous select_action for observation histories."
            )
        policy_chunk = chunk_length(policy)
        self.chunk_size = policy_chunk if chunk_size is None else chunk_size
        if not 1 <= self.chunk_size <= policy_chunk:
            raise ValueError(f"chunk_size must be in [1, {policy_chunk}] (the policy's chunk), got {self.chunk_size}.")
        self.overlap_bounds = overlap_bounds or (1, max(1, self.chunk_size // 2))
        low, high = self.overlap_bounds
        if adaptive_overlap and not 1 <= low <= high < self.chunk_size:
            raise ValueError(f"overlap_bounds must satisfy 1 <= min <= max < H={self.chunk_size}, got {self.overlap_bounds}.")
        if mode != "sync" and not 1 <= overlap < self.chunk_size:
            raise ValueError(f"overlap K_ov must be in [1, H-1] = [1, {self.chunk_size - 1}], got {overlap}.")
        if control_period_s <= 0:
            raise ValueError(f"control_period_s must be positive, got {control_period_s}.")
        self.policy = policy
        self.mode = mode
        self.overlap = overlap
        self.control_period_s = control_period_s
        self.adaptive_overlap = adaptive_overlap
        self.postprocessor = postprocessor
        self.seed = seed
        # Re-entrant: a signal handler (Ctrl-C) that calls close() or reset() runs in the thread that
        # may be inside select_action, holding the lock.
        self._lock = threading.RLock()
        self._worker = DaemonWorker("ctvam-inference")
        self._closed = False
        self.reset()

    # ----- lifecycle ----------------------------------------------------------------------------

    def reset(self) -> None:
        """Start a new episode: wait out an in-flight inference (its result is dropped), clear everything."""
        with self._lock:
            self._drop_pending()
            self.policy.reset()
            self._generator = torch.Generator()
            if self.seed is not None:
                self._generator.manual_seed(self.seed)
            else:
                self._generator.seed()
            self._plan: deque[tuple[Tensor, int, int]] = deque()  # (action, chunk_id, index)
            self._pending: tuple[Future, int, int] | None = None  # (future, K, start step)
            self._step = 0
            self.chunks: list[Chunk] = []  # completed inferences, in hand-over order
            self.inference_starts: list[int] = []  # control step of every inference started, in flight included
            self.executed: list[ExecutedStep] = []

    def close(self, timeout: float | None = None) -> None:
        """Stop the worker, waiting at most ``timeout`` seconds (None: no limit) for an inference in
        flight; after that, every select_action raises (one waiting for a chunk in another thread within
        POLL_S). An inference still running is abandoned: its daemon thread never holds process exit.
        Idempotent, and safe from a signal handler that interrupted select_action."""
        if self._closed:
            return
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        # The flag before the lock: a control loop in another thread that waits for a chunk, or takes the
        # lock step after step (Python's locks are not fair), raises instead of holding this call off.
        self._closed = True
        if self._lock.acquire(timeout=-1 if deadline is None else max(0.0, deadline - time.monotonic())):
            try:
                self._drop_pending(None if deadline is None else max(0.0, deadline - time.monotonic()), cancel=False)
            finally:
                self._lock.release()
        self._worker.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        # On an exception (Ctrl-C among them) the process is likely on its way out: a bounded wait.
        self.close(timeout=None if exc_type is None else self.EXIT_TIMEOUT_S)

    def _drop_pending(self, timeout: float | None = None, cancel: bool = True) -> None:
        """Forget the inference in flight, waiting (at most ``timeout`` s) for it to finish: its result
        (or error) belongs to a dropped plan. cancel=False leaves a call not yet started to the worker
        (close: Future.cancel would wake the waiter of a select_action that a signal handler interrupted,
        from inside that handler)."""
        pending = getattr(self, "_pending", None)
        self._pending = None
        if pending is not None and not (cancel and pending[0].cancel()):
            wait([pending[0]], timeout=timeout)

    # ----- control step -------------------------------------------------------------------------

    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        """The action (B, d_a) for this control step, given its (preprocessed) observation.

        Blocks only when the plan is empty and the next chunk is still being computed (counted in
        `executed[-1].wait_s`). An exception raised by the worker is re-raised here.
        """
        with self._lock:
            if self._closed:
                raise RuntimeError("AsyncChunkQueue is closed.")
            self._raise_worker_error()
            wait_s = 0.0
            if not self._plan:
                if self._pending is None:  # cold start, or sync mode: infer from this observation now
                    self._submit(batch, overlap=0)
                wait_s = self._take_over()
            if self.mode != "sync" and self._pending is None and len(self._plan) <= self.target_overlap():
                self._submit(batch, overlap=len(self._plan))
            action, chunk_id, index = self._plan[0]
            # If the postprocessor raises, the action stays first in the plan and is not counted as executed.
            out = action if self.postprocessor is None else self.postprocessor(action)
            if self._closed:  # closed meanwhile (a signal handler, another thread): no action after close()
                raise RuntimeError("AsyncChunkQueue was closed during select_action; no action is returned.")
            self._plan.popleft()
            self.executed.append(ExecutedStep(action, chunk_id, index, wait_s))
            self._step += 1
        return out

    def target_overlap(self) -> int:
        """K_ov for the next inference: fixed, or ceil(L / dt) from the recent latencies."""
        if not self.adaptive_overlap or not self.chunks:
            return self.overlap
        latency = max(c.latency_s for c in self.chunks[-self.LATENCY_WINDOW :])
        low, high = self.overlap_bounds
        return min(max(math.ceil(latency / self.control_period_s), low), high)

    @property
    def stall_s(self) -> float:
        return sum(s.wait_s for s in self.executed)

    # ----- worker -------------------------------------------------------------------------------

    def _submit(self, batch: dict[str, Tensor], overlap: int) -> None:
        y_ov = torch.stack([a for a, _, _ in list(self._plan)[:overlap]], dim=1) if overlap else None
        future = self._worker.submit(self._infer, batch, y_ov)
        self._pending = (future, overlap, self._step)
        self.inference_starts.append(self._step)

    def _infer(self, batch: dict[str, Tensor], y_ov: Tensor | None) -> tuple[Tensor, float]:
        start = time.perf_counter()
        if isinstance(self.policy, CTVAMPolicy):
            shape = (batch[OBS_STATE].shape[0], chunk_length(self.policy), self.policy.action_dim)
            noise = uniform_noise(shape, generator=self._generator)
            inpainting = self.mode if self.mode in LEFTOVER_JOINS else "none"
            # All K_ov leftover actions execute while this chunk is computed: the delay, all of it pinned.
            delay = None if y_ov is None else y_ov.shape[1]
            chunk = self.policy.predict_action_chunk(
                batch, noise=noise, prev_chunk_left_over=y_ov, inference_delay=delay, inpainting=inpainting, pinned=delay
            )
        else:
            if self.policy.config.observation_delta_indices is not None:
                # Trained on observations with a time axis (Diffusion Policy): hand them one of length 1.
                batch = {k: v[:, None] if k.startswith("observation.") and isinstance(v, Tensor) else v for k, v in batch.items()}
            with torch.no_grad():
                chunk = self.policy.predict_action_chunk(batch)
        return chunk[:, : self.chunk_size], time.perf_counter() - start

    def _take_over(self) -> float:
        """Wait for the pending chunk and append its actions from index K to the (empty) plan."""
        future, overlap, start_step = self._pending
        start = time.perf_counter()
        while not future.done():  # polled, so that close() (from anywhere) ends the wait
            if self._closed:
                raise RuntimeError("AsyncChunkQueue was closed while select_action waited for a chunk.")
            wait([future], timeout=self.POLL_S)
        try:
            actions, latency = future.result()
        finally:
            self._pending = None
        wait_s = time.perf_counter() - start
        chunk_id = len(self.chunks)
        self.chunks.append(Chunk(actions, overlap, start_step, latency))
        for index in range(overlap, actions.shape[1]):
            self._plan.append((actions[:, index], chunk_id, index))
        return wait_s

    def _raise_worker_error(self) -> None:
        if self._pending is not None and self._pending[0].done() and self._pending[0].exception() is not None:
            error = self._pending[0].exception()
            self._pending = None
            raise error


class ControlClock:
    """Paces a control loop at period dt, as a robot's controller would.

    A step lasts dt plus whatever it waited for an action (the exposed stall, measured by the queue).
    Time the loop itself spends beyond dt (simulation, rendering, processing) is sim overhead: it is
    not stall and is summed in `overrun_s` instead, so the real-time-equivalent duration
    T = N dt + S never contains it.
    """

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.overrun_s = 0.0
        self._step_start: float | None = None

    def start_step(self) -> None:
        self._step_start = time.perf_counter()

    def end_step(self, wait_s: float) -> None:
        busy = time.perf_counter() - self._step_start - wait_s
        if busy < self.period_s:
            time.sleep(self.period_s - busy)
        else:
            self.overrun_s += busy - self.period_s
