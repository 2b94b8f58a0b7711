"""lerobot-policy-server serves CT-VAM (FCI joining chunks inside LeRobot's server) to LeRobot's remote client and
to lerobot-rollout --inference.type=remote driving the simulated Fetch robot, on 127.0.0.1."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.inference import ChunkRequest, ExecutionMode, FeatureSpec, ObservationSnapshot, RemoteInferenceConfig
from lerobot.policies import QueueSnapshot, RTCConfig
from lerobot.remote_inference import ExecutionConfig, ModelConfig, ProtocolError, RemoteClient, ServerConfig, load_deployment
from lerobot.transport import ZenohConfig

from conftest import default_sigint, write_fetch_checkpoint
from lerobot_ctvam.bench.delays import free_port
from lerobot_ctvam.envs.fetch_sim import ACTION_FEATURE as ACTION
from lerobot_ctvam.envs.fetch_sim import ROBOT_ACTION_NAMES, ROBOT_STATE_NAMES, SEMANTICS, observation_features
from lerobot_ctvam.envs.fetch_spec import CAMERAS

pytestmark = pytest.mark.slow  # lerobot-policy-server and lerobot-rollout processes

BIN = Path(sys.executable).parent
IMAGE = 32
FPS = 25
TASK = "push the block to the red target"
DEPLOYMENT = "ctvam_push"
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}


def server_config(checkpoint: Path, features: list[FeatureSpec]) -> ServerConfig:
    """The server's config, for `load_deployment` (what lerobot-policy-server runs before it serves; the
    endpoint is not opened)."""
    return ServerConfig(
        deployment=DEPLOYMENT, model=ModelConfig(repo_or_path=str(checkpoint), device="cpu"), semantics=SEMANTICS,
        execution=ExecutionConfig(supported_modes=["chunk", "rtc_guided"], action_fps=FPS, rtc=RTCConfig(execution_horizon=8)),
        zenoh=ZenohConfig(listen_endpoints=["tcp/127.0.0.1:7447"]), features=features, action_feature=ACTION,
    )  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_fetch_checkpoint(tmp_path_factory.mktemp("serve") / "ckpt", task="push")


@dataclass
class Server:
    endpoint: str
    process: subprocess.Popen
    log: Path


@pytest.fixture(scope="module")
def server(checkpoint, tmp_path_factory):
    """`lerobot-policy-server` serving the checkpoint with docs/deploy.md's flags (stopped by the module's last test)."""
    port = free_port()
    args = [
        f"--deployment={DEPLOYMENT}", f"--model.repo_or_path={checkpoint}", "--model.device=cpu",
        f"--semantics={SEMANTICS}", f"--zenoh.listen_endpoints=[tcp/127.0.0.1:{port}]",
        "--execution.supported_modes=[chunk,rtc_guided]", f"--execution.action_fps={FPS}",
        "--execution.rtc.execution_horizon=8",
        f"--features={json.dumps([asdict(f) for f in observation_features(IMAGE)])}", f"--action_feature={json.dumps(asdict(ACTION))}",
    ]  # fmt: skip
    log = tmp_path_factory.mktemp("server") / "server.log"
    with log.open("w") as out:
        process = subprocess.Popen(
            [str(BIN / "lerobot-policy-server"), *args], stdout=out, stderr=subprocess.STDOUT, env=ENV,
            preexec_fn=default_sigint,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while "Policy server ready" not in log.read_text():
            assert process.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        yield Server(f"tcp/127.0.0.1:{port}", process, log)
    finally:
        if process.poll() is None:
            process.kill()


def client_config(endpoint: str, **overrides) -> RemoteInferenceConfig:
    return RemoteInferenceConfig(
        endpoint=endpoint, deployment=DEPLOYMENT, semantics=SEMANTICS, mode="rtc_guided", **overrides
    )


def admit(client: RemoteClient, features: list[FeatureSpec], semantics: str = SEMANTICS) -> None:
    client.admit(
        features=tuple(features), action_feature=ACTION, semantics=semantics, action_interval=1 / FPS, mode="rtc_guided"
    )


def request(leftover: torch.Tensor | None, delay: int, sequence: int) -> ChunkRequest:
    """One observation of fetch_sim's shapes with the client's unexecuted actions, as LeRobot's engine sends it."""
    rng = np.random.default_rng(sequence)
    features = {
        "observation.state": rng.standard_normal(len(ROBOT_STATE_NAMES)).astype(np.float32),
        **{f"observation.images.{v}": rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8) for v in CAMERAS},
    }
    observation = ObservationSnapshot(features, time.monotonic(), TASK, observation_id=f"obs{sequence}")
    continuation = QueueSnapshot(0, sequence, 0, leftover, leftover, ())
    return ChunkRequest(observation, continuation, f"req{sequence}", 0, ExecutionMode.RTC_GUIDED, delay, time.monotonic())


@pytest.mark.timeout(180)
def test_fci_joins_the_chunk_the_server_sends_to_the_client_s_leftover(server):
    client = RemoteClient.connect(client_config(server.endpoint))
    try:
        admit(client, observation_features(IMAGE))
        first = client.infer(request(None, delay=0, sequence=1))
        assert first.model_actions.shape == (8, len(ROBOT_ACTION_NAMES))
        leftover = first.model_actions[3:]  # normalised: what the client still holds after 3 actions
        second = client.infer(request(leftover, delay=3, sequence=2))
        # FCI inside LeRobot's server: the 2 actions sure to run during inference (delay 3 = ceil(L * fps)) are
        # the client's own, exactly.
        assert torch.equal(second.model_actions[:2], leftover[:2])
        assert not torch.allclose(second.model_actions[2], leftover[2], atol=1e-3)  # then it replans
    finally:
        client.close()


@pytest.mark.timeout(180)
def test_bad_deployments_and_requests_get_clear_errors_and_the_server_keeps_serving(server, checkpoint):
    # The deployment is checked against the checkpoint before serving (CT-VAM's validate_chunk_input_features).
    side = FeatureSpec("observation.images.side", (IMAGE, IMAGE, 3), "uint8", "rgb", semantics=SEMANTICS)
    bad = [*observation_features(IMAGE, state_dim=7)[:2], side]  # state of 7, no gripper camera, an unknown camera
    with pytest.raises(ValueError, match=r"missing \['observation.images.gripper'\]") as error:
        load_deployment(server_config(checkpoint, bad))
    assert "observation.images.side" in str(error.value) and "(7,)" in str(error.value) and "(10,)" in str(error.value)
    # Any camera resolution is served: the preprocessor resizes it.
    load_deployment(server_config(checkpoint, observation_features(48)))
    # A robot that does not give what the deployment declares is refused at admission, naming the field.
    for features, semantics, expected in [
        (observation_features(48), SEMANTICS, "'observation.images.external' field 'shape'"),
        (observation_features(IMAGE), "so101-position-v1", "Semantic convention differs"),
    ]:
        client = RemoteClient.connect(client_config(server.endpoint))
        try:
            with pytest.raises(ProtocolError, match=expected):
                admit(client, features, semantics)
        finally:
            client.close()
    client = RemoteClient.connect(client_config(server.endpoint))  # the same server still serves a correct client
    try:
        admit(client, observation_features(IMAGE))
        assert client.infer(request(None, delay=0, sequence=1)).canonical_actions.shape == (8, 4)
    finally:
        client.close()


@pytest.mark.timeout(180)
def test_lerobot_rollout_drives_the_simulated_robot_through_the_server(server, tmp_path):
    results = tmp_path / "results.json"
    run = subprocess.run(
        [
            str(BIN / "lerobot-rollout"), "--robot.type=fetch_sim", f"--robot.image_size={IMAGE}",
            "--robot.episode_length=10", f"--robot.results_path={results}",
            f"--robot.calibration_dir={tmp_path / 'calibration'}", "--inference.type=remote",
            f"--inference.endpoint={server.endpoint}", f"--inference.deployment={DEPLOYMENT}",
            f"--inference.semantics={SEMANTICS}", "--inference.mode=rtc_guided", "--inference.refill_seconds=0.2",
            f"--task={TASK}", f"--fps={FPS}", "--duration=4", "--return_to_initial_position=false",
            "--play_sounds=false",
        ],
        capture_output=True, text=True, timeout=150, env=ENV, cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Remote rollout admitted" in run.stderr and "Rollout finished" in run.stderr, run.stderr[-3000:]
    summary = json.loads(results.read_text())["summary"]  # written by the robot's disconnect
    assert summary["episodes"] >= 1 and summary["steps"] > summary["held_steps"]  # the served commands moved it


def test_the_server_stops_cleanly_on_ctrl_c(server):
    """Last in the module: the server the tests above used exits 0 on SIGINT, with no worker failure logged."""
    server.process.send_signal(signal.SIGINT)  # how an operator stops it
    server.process.wait(timeout=30)
    log = server.log.read_text()
    assert server.process.returncode == 0, log[-3000:]
    assert "Policy worker failure" not in log, log[-3000:]
