"""AsyncChunkQueue on a real (tiny, untrained) CT-VAM: hand-over schedule, exact FCI overlap, stall, errors, shutdown."""

import math
import threading
import time

import pytest
import torch

from conftest import tiny_batch, tiny_config
from lerobot_ctvam.runtime.async_queue import AsyncChunkQueue, ControlClock
from lerobot_ctvam.sampling.flow import Overlap, euler_sample, uniform_noise
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

H = 8


class SlowPolicy(CTVAMPolicy):
    """The real policy, with a known extra latency per chunk (and an optional failure on a given call)."""

    delay_s = 0.0
    fail_on_call: int | None = None

    def predict_action_chunk(self, batch, **kwargs):
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls == self.fail_on_call:
            raise RuntimeError("inference failed on purpose")
        time.sleep(self.delay_s)
        return super().predict_action_chunk(batch, **kwargs)


def make_policy(delay_s=0.0, fail_on_call=None) -> SlowPolicy:
    torch.manual_seed(0)
    policy = SlowPolicy(tiny_config())
    policy.delay_s, policy.fail_on_call = delay_s, fail_on_call
    return policy


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Intra-op threads fight over busy shared cores (latency can jump from ms to s): timing tests use one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def observation():
    batch = tiny_batch(tiny_config(), batch_size=2)
    return {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}


def run(queue: AsyncChunkQueue, observation, steps: int, clock: ControlClock | None = None) -> list[torch.Tensor]:
    actions = []
    for _ in range(steps):
        if clock:
            clock.start_step()
        actions.append(queue.select_action(observation))
        if clock:
            clock.end_step(queue.executed[-1].wait_s)
    return actions


def expected_schedule(mode: str, k: int, steps: int) -> list[tuple[int, int]]:
    """(chunk, index) of every executed step: chunk 0 from index 0, every later chunk from index K (0 in sync)."""
    skip = 0 if mode == "sync" else k
    schedule = [(0, i) for i in range(H)]
    chunk = 1
    while len(schedule) < steps:
        schedule += [(chunk, i) for i in range(skip, H)]
        chunk += 1
    return schedule[:steps]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode,k", [("sync", 0), ("async", 4), ("async", 2), ("hard", 3), ("fci", 4), ("fci", 1), ("rtc", 3)])
def test_executed_stream_follows_the_schedule(mode, k, observation):
    steps = 29
    with AsyncChunkQueue(make_policy(), mode=mode, overlap=max(k, 1), seed=0) as queue:
        actions = run(queue, observation, steps)
        assert [(s.chunk_id, s.index) for s in queue.executed] == expected_schedule(mode, k, steps)
        # What came out is exactly the chunk entry the schedule names, in order.
        for action, step in zip(actions, queue.executed, strict=True):
            assert torch.equal(action, queue.chunks[step.chunk_id].actions[:, step.index])
        # Inference starts: step 0, then whenever K actions are left (sync: when none are).
        new_per_chunk = H if mode == "sync" else H - k
        assert queue.inference_starts == list(range(0, steps, new_per_chunk))
        assert [c.start_step for c in queue.chunks] == queue.inference_starts[: len(queue.chunks)]
        assert [c.overlap for c in queue.chunks[1:]] == [0 if mode == "sync" else k] * (len(queue.chunks) - 1)


def replay(policy, observation, queue, mode):
    """Every chunk the queue got, recomputed from the same observation, Y_ov and seeded noise draws,
    straight through the policy's sampler (FCI's eps_ov = the chunk noise's first K rows)."""
    generator = torch.Generator().manual_seed(queue.seed)
    chunks = []
    for chunk in queue.chunks:
        noise = uniform_noise((2, H, 4), generator=generator)
        overlap = None
        if chunk.overlap and mode in ("fci", "hard"):
            y_ov = torch.stack([queue.executed[chunk.start_step + j].action for j in range(chunk.overlap)], dim=1)
            overlap = Overlap(y_ov, noise[:, : chunk.overlap], mode=mode)
        policy.reset()
        obs = policy._observation(policy._remember(observation))
        chunks.append(euler_sample(lambda a, tau: policy.model.velocity(a, tau, policy.model.encode(obs)), noise, policy.config.num_inference_steps, overlap))
    return chunks


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["fci", "hard"])
def test_overlap_equals_the_remaining_actions_exactly(mode, observation):
    k = 4
    policy = make_policy()
    with AsyncChunkQueue(policy, mode=mode, overlap=k, seed=0) as queue:
        run(queue, observation, 40)
    assert len(queue.chunks) >= 6
    for chunk, expected in zip(queue.chunks, replay(policy, observation, queue, mode), strict=True):
        torch.testing.assert_close(chunk.actions, expected, rtol=0, atol=0)  # the sampler's own output
    for chunk in queue.chunks[1:]:
        # Y_ov: the K actions executed from the old plan while this chunk was being computed.
        y_ov = torch.stack([queue.executed[chunk.start_step + j].action for j in range(k)], dim=1)
        assert torch.equal(chunk.actions[:, :k], y_ov)  # bit-exact at tau = 1


@pytest.mark.timeout(60)
def test_without_inpainting_the_overlap_is_free(observation):
    policy = make_policy()
    with AsyncChunkQueue(policy, mode="async", overlap=4, seed=0) as queue:
        run(queue, observation, 16)
    for chunk, expected in zip(queue.chunks, replay(policy, observation, queue, "async"), strict=True):
        torch.testing.assert_close(chunk.actions, expected, rtol=0, atol=0)  # sampled with no overlap at all


@pytest.mark.timeout(60)
def test_postprocessor_applies_on_the_way_out(observation):
    with AsyncChunkQueue(make_policy(), mode="fci", overlap=4, seed=0, postprocessor=lambda a: 10 * a + 1) as queue:
        out = run(queue, observation, 10)
        for action, step in zip(out, queue.executed, strict=True):
            assert torch.equal(action, 10 * step.action + 1)


def latency_beyond_window(queue: AsyncChunkQueue, window_s: float) -> float:
    """What eq. app_stall_async says async FCI exposes after the cold start: each later call's measured
    latency beyond the K dt window that the executing chunk's overlap covers."""
    return sum(max(0.0, c.latency_s - window_s) for c in queue.chunks[1:])


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_stall_accounting_with_a_known_delay(observation):
    """A policy slowed by D per chunk, dt = 50 ms, K = 4 (window 200 ms). Generous margins: shared CPUs."""
    dt, k, steps = 0.05, 4, 24
    n_chunks = math.ceil(steps / (H - k))  # async: calls started within the episode

    # sync: every inference is exposed, S >= n * D.
    delay = 0.3
    with AsyncChunkQueue(make_policy(delay), mode="sync", control_period_s=dt, seed=0) as queue:
        run(queue, observation, steps, ControlClock(dt))
        assert len(queue.chunks) == steps // H
        assert len(queue.chunks) * delay <= queue.stall_s <= len(queue.chunks) * (delay + 0.25)

    # FCI, L = D + small < K dt: only the cold start is exposed. On a loaded CPU a call can still outlast
    # the window, and then only its excess over K dt may show (a queue that waited for every call, as
    # sync does, would expose whole latencies: K dt = 200 ms more per chunk).
    delay = 0.08
    with AsyncChunkQueue(make_policy(delay), mode="fci", overlap=k, control_period_s=dt, seed=0) as queue:
        run(queue, observation, steps, ControlClock(dt))
        cold = queue.executed[0].wait_s
        assert cold >= delay
        assert queue.stall_s - cold <= latency_beyond_window(queue, k * dt) + 0.1

    # FCI, L = D + small > K dt: each later chunk exposes about D - K dt, as eq. app_stall_async says.
    delay = 0.45
    with AsyncChunkQueue(make_policy(delay), mode="fci", overlap=k, control_period_s=dt, seed=0) as queue:
        run(queue, observation, steps, ControlClock(dt))
        later = len(queue.chunks) - 1
        assert len(queue.inference_starts) == n_chunks
        exposed = queue.stall_s - queue.executed[0].wait_s
        assert later * (delay - k * dt) <= exposed <= later * (delay - k * dt + 0.2)
        assert exposed == pytest.approx(latency_beyond_window(queue, k * dt), abs=0.1 * later)


@pytest.mark.timeout(60)
def test_adaptive_overlap_follows_the_measured_latency(observation):
    dt = 0.05
    with AsyncChunkQueue(
        make_policy(0.12), mode="fci", overlap=1, control_period_s=dt, adaptive_overlap=True, overlap_bounds=(1, 4), seed=0
    ) as queue:
        run(queue, observation, 20, ControlClock(dt))
        for i, chunk in enumerate(queue.chunks[1:], start=1):
            recent = max(c.latency_s for c in queue.chunks[max(0, i - 5) : i])
            assert chunk.overlap == min(max(math.ceil(recent / dt), 1), 4)
        assert all(c.overlap >= 3 for c in queue.chunks[1:])  # 120 ms of sleep alone needs K >= 3 at 50 ms


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fail_on_call", [1, 2, 3])
def test_worker_exception_reaches_the_caller(fail_on_call, observation):
    with AsyncChunkQueue(make_policy(fail_on_call=fail_on_call), mode="fci", overlap=4, seed=0) as queue:
        with pytest.raises(RuntimeError, match="on purpose"):
            run(queue, observation, 30)
        queue.reset()  # usable again after the error
        queue.policy.fail_on_call = None
        assert len(run(queue, observation, 10)) == 10


@pytest.mark.timeout(30)
def test_reset_and_close_never_deadlock(observation):
    queue = AsyncChunkQueue(make_policy(0.4), mode="fci", overlap=4, seed=0)
    run(queue, observation, 5)  # an inference is now in flight
    assert len(queue.inference_starts) > len(queue.chunks)
    queue.reset()
    assert queue.executed == [] and queue.inference_starts == []
    assert len(run(queue, observation, 3)) == 3  # a fresh episode starts with a cold start
    assert queue.executed[0].wait_s >= 0.4

    # close() while another thread is blocked waiting for a chunk.
    errors = []

    def control_loop():
        try:
            run(queue, observation, 20)
        except RuntimeError as error:
            errors.append(error)

    thread = threading.Thread(target=control_loop)
    thread.start()
    time.sleep(0.1)
    queue.close()
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert errors and "closed" in str(errors[0])
    queue.close()  # idempotent
    queue.reset()  # harmless after close
    with pytest.raises(RuntimeError, match="closed"):
        queue.select_action(observation)


def test_invalid_settings_are_refused():
    policy = make_policy()
    with pytest.raises(ValueError, match="mode"):
        AsyncChunkQueue(policy, mode="bid")
    with pytest.raises(ValueError, match="overlap"):
        AsyncChunkQueue(policy, mode="fci", overlap=H)
    with pytest.raises(ValueError, match="chunk_size"):
        AsyncChunkQueue(policy, chunk_size=H + 1)


def test_observation_histories_are_refused():
    with pytest.raises(ValueError, match="n_obs_steps=1"):
        AsyncChunkQueue(CTVAMPolicy(tiny_config(n_obs_steps=2)), mode="fci")


def lerobot_policy(kind: str):
    """LeRobot's own ACT and Diffusion Policy, tiny and without pretrained ResNet weights."""
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    config = tiny_config()
    features = dict(input_features=config.input_features, output_features=config.output_features, device="cpu")
    torch.manual_seed(0)
    if kind == "act":
        return ACTPolicy(ACTConfig(**features, chunk_size=H, n_action_steps=H, dim_model=32, dim_feedforward=64,
                                   n_encoder_layers=1, n_decoder_layers=1, pretrained_backbone_weights=None))
    return DiffusionPolicy(DiffusionConfig(**features, n_obs_steps=1, horizon=H, n_action_steps=H, down_dims=(32, 64),
                                           crop_shape=None, pretrained_backbone_weights=None, use_group_norm=True,
                                           num_inference_steps=2))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["act", "diffusion"])
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_any_lerobot_chunking_policy_runs_sync_and_async(kind, mode, observation):
    policy = lerobot_policy(kind).eval()
    obs = {k: v for k, v in observation.items() if k != "observation.task_id"}
    with AsyncChunkQueue(policy, mode=mode, overlap=4, seed=0) as queue:
        actions = run(queue, obs, 12)
    assert queue.chunk_size == H and len(actions) == 12 and all(a.shape == (2, 4) for a in actions)
    assert [(s.chunk_id, s.index) for s in queue.executed] == expected_schedule(mode, 4, 12)


@pytest.mark.timeout(60)
def test_ctrl_c_while_waiting_for_a_chunk_stops_cleanly(observation):
    """A real SIGALRM handler closes the queue while select_action waits on a slow inference (the
    non-re-entrant lock of old deadlocked here), then interrupts the control loop."""
    import signal

    queue = AsyncChunkQueue(make_policy(delay_s=3.0), mode="fci", overlap=4, seed=0)

    def on_signal(signum, frame):
        queue.close(timeout=0.1)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, on_signal)
    start = time.perf_counter()
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        with pytest.raises(KeyboardInterrupt):
            queue.select_action(observation)  # cold start: waits for the 3 s inference
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert time.perf_counter() - start < 2.0
    with pytest.raises(RuntimeError, match="closed"):
        queue.select_action(observation)


@pytest.mark.timeout(60)
def test_a_failing_postprocessor_executes_nothing(observation):
    calls = []

    def postprocessor(action):
        calls.append(1)
        if len(calls) == 3:
            raise ValueError("postprocessor failed on purpose")
        return action

    with AsyncChunkQueue(make_policy(), mode="fci", overlap=4, seed=0, postprocessor=postprocessor) as queue:
        run(queue, observation, 2)
        with pytest.raises(ValueError, match="on purpose"):
            queue.select_action(observation)
        assert len(queue.executed) == 2  # the action that never came out is not recorded
        retried = queue.select_action(observation)
        assert torch.equal(retried, queue.chunks[0].actions[:, 2]) and queue.executed[-1].index == 2
