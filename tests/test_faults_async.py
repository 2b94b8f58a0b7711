"""AsyncChunkQueue under faults: a stuck inference never holds close() past its timeout nor the process
past its exit, and no select_action returns an action after close()."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from conftest import default_sigint, tiny_batch, tiny_config

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime.async_queue import AsyncChunkQueue

TESTS = Path(__file__).parent


class StuckPolicy(CTVAMPolicy):
    """predict_action_chunk blocks until `release` is set, or `stuck_s` passed (an inference that hangs)."""

    release: threading.Event
    stuck_s: float | None = None

    def predict_action_chunk(self, batch, **kwargs):
        self.release.wait(self.stuck_s)
        return super().predict_action_chunk(batch, **kwargs)


@pytest.fixture
def stuck():
    torch.manual_seed(0)
    policy = StuckPolicy(tiny_config())
    policy.release = threading.Event()
    yield policy
    policy.release.set()  # let the abandoned worker thread finish


@pytest.fixture(scope="module")
def observation():
    batch = tiny_batch(tiny_config(), batch_size=1)
    return {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}


def test_the_inference_thread_is_a_daemon(stuck):
    queue = AsyncChunkQueue(stuck, mode="fci", overlap=4)
    assert queue._worker._thread.daemon
    queue.close(timeout=0)


@pytest.mark.timeout(30)
def test_close_from_another_thread_keeps_its_timeout_while_select_action_waits(stuck, observation):
    queue = AsyncChunkQueue(stuck, mode="fci", overlap=4)
    errors, ended = [], []

    def control_loop():
        try:
            queue.select_action(observation)  # cold start: waits for the stuck inference
        except RuntimeError as error:
            errors.append(error)
        ended.append(time.perf_counter())

    thread = threading.Thread(target=control_loop, daemon=True)
    thread.start()
    time.sleep(0.3)
    start = time.perf_counter()
    queue.close(timeout=0.2)
    took = time.perf_counter() - start
    thread.join(timeout=5)
    assert took < 0.5, f"close(timeout=0.2) took {took:.2f} s"
    assert not thread.is_alive() and ended[0] - start < 0.5
    assert errors and "closed" in str(errors[0])


@pytest.mark.timeout(30)
def test_a_signal_handler_that_closes_the_queue_gets_no_action_back(stuck, observation):
    """The handler returns normally (no KeyboardInterrupt): the interrupted select_action must raise."""
    stuck.stuck_s = 5.0  # this test's SIGALRM replaces pytest-timeout's: no hang forever if it fails
    queue = AsyncChunkQueue(stuck, mode="fci", overlap=4)
    previous = signal.signal(signal.SIGALRM, lambda signum, frame: queue.close(timeout=0.1))
    start = time.perf_counter()
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        with pytest.raises(RuntimeError, match="closed"):
            queue.select_action(observation)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert time.perf_counter() - start < 2.0


@pytest.mark.timeout(30)
def test_close_during_the_postprocessor_returns_no_action(observation):
    torch.manual_seed(0)
    queue = AsyncChunkQueue(CTVAMPolicy(tiny_config()), mode="fci", overlap=4)
    queue.postprocessor = lambda action: (queue.close(), action)[1]
    with pytest.raises(RuntimeError, match="closed during select_action"):
        queue.select_action(observation)
    assert queue.executed == []


CHILD = """
import signal, sys, threading, time
sys.path.insert(0, {tests!r})
import torch
from conftest import tiny_batch, tiny_config
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime.async_queue import AsyncChunkQueue

class Stuck(CTVAMPolicy):
    def predict_action_chunk(self, batch, **kwargs):
        threading.Event().wait()  # never returns

batch = tiny_batch(tiny_config(), batch_size=1)
obs = {{k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}}
queue = AsyncChunkQueue(Stuck(tiny_config()), mode="fci", overlap=4)
how = sys.argv[1]
if how == "close_then_exit":
    def on_sigint(signum, frame):
        queue.close(timeout=0.5)
        sys.exit(3)
    signal.signal(signal.SIGINT, on_sigint)
print("waiting", flush=True)
if how == "with_block":
    with queue:
        queue.select_action(obs)
else:
    queue.select_action(obs)
"""


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("how, returncode", [("with_block", -signal.SIGINT), ("close_then_exit", 3)])
def test_a_process_with_a_stuck_inference_exits_on_sigint(how, returncode):
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(tests=str(TESTS)), how],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"}, preexec_fn=default_sigint,
    )  # fmt: skip
    try:
        assert child.stdout.readline().strip() == "waiting"
        time.sleep(0.5)  # inside select_action, waiting for the stuck inference
        child.send_signal(signal.SIGINT)
        # Before: never (the executor's thread was joined at exit). The bound is loose: on two busy shared
        # cores the interpreter's own teardown (torch, LeRobot) takes several seconds.
        code = child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    stderr = child.stderr.read()
    # An uncaught KeyboardInterrupt ends the with-block variant; the handler's sys.exit(3) the other. Python exits
    # by SIGINT after an uncaught KeyboardInterrupt, or with status 1 where an exit hook runs Python code
    # (torch's dump_compile_times does once tabulate, a dependency of NNCF, is installed).
    if how == "with_block":
        assert code in (returncode, 1) and stderr.rstrip().endswith("KeyboardInterrupt"), stderr[-2000:]
    else:
        assert code == returncode, stderr[-2000:]


BUSY_CHILD = """
import sys, threading, time
sys.path.insert(0, {tests!r})
import torch
from conftest import tiny_batch, tiny_config
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime.async_queue import AsyncChunkQueue

class Busy(CTVAMPolicy):
    def predict_action_chunk(self, batch, **kwargs):
        end = time.perf_counter() + 1.0
        while time.perf_counter() < end:  # torch ops: the GIL released and taken back each time
            torch.randn(32, 32) @ torch.randn(32, 32)
        return super().predict_action_chunk(batch, **kwargs)

batch = tiny_batch(tiny_config(), batch_size=1)
obs = {{k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}}
queue = AsyncChunkQueue(Busy(tiny_config()), mode="fci", overlap=4)
threading.Thread(target=lambda: queue.select_action(obs), daemon=True).start()
time.sleep(0.3)
queue.close(timeout=0)
"""


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_exiting_during_an_inference_does_not_abort_the_process():
    """A daemon thread that re-enters Python while the interpreter finalises is pthread_exit-ed from
    inside torch's C++ frames: std::terminate, exit status 134. The worker's exit hook lets it finish."""
    result = subprocess.run(
        [sys.executable, "-c", BUSY_CHILD.format(tests=str(TESTS))], capture_output=True, text=True, timeout=240,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert result.returncode == 0 and "terminate called" not in result.stderr, result.stderr[-2000:]
