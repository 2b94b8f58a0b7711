"""ctvam-serve: LeRobot's policy server and robot client with CT-VAM and the simulated robot, on 127.0.0.1."""

import json
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import pytest
import torch
from lerobot.async_inference.configs import PolicyServerConfig, RobotClientConfig
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.async_inference.robot_client import RobotClient
from lerobot.transport import services_pb2, services_pb2_grpc

from conftest import write_fetch_checkpoint
from lerobot_ctvam.envs.config_fetch_sim import FetchSimConfig
from lerobot_ctvam.serve import start_server

IMAGE = 32
TASK = "push the block to the red target"


def default_sigint() -> None:
    """A child of a process that ignores SIGINT (a CI runner, a background shell) inherits the ignore, and
    Python then installs no KeyboardInterrupt handler: give it the default, as a terminal would."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_for_line(path: Path, text: str, process: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in path.read_text():
        assert process.poll() is None and time.monotonic() < deadline, path.read_text()[-3000:]
        time.sleep(0.2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_fetch_checkpoint(tmp_path_factory.mktemp("serve") / "ckpt", task="push")


@pytest.mark.timeout(180)
def test_fci_joins_the_chunks_sent_over_the_network_exactly(tmp_path, checkpoint):
    port = free_port()
    server, _ = start_server(PolicyServerConfig(host="127.0.0.1", port=port, fps=25, inference_latency=0.0))
    config = RobotClientConfig(
        robot=FetchSimConfig(image_size=IMAGE, calibration_dir=tmp_path / "calibration"),
        server_address=f"127.0.0.1:{port}", policy_type="ctvam", pretrained_name_or_path=str(checkpoint),
        policy_device="cpu", actions_per_chunk=8, chunk_size_threshold=0.6, aggregate_fn_name="latest_only",
        fps=25, task=TASK,
    )  # fmt: skip
    client = RobotClient(config)
    received: list[dict[int, torch.Tensor]] = []
    aggregate = client._aggregate_action_queues

    def record(timed_actions, aggregate_fn=None):  # every chunk as it arrives, by timestep
        received.append({a.get_timestep(): a.get_action().clone() for a in timed_actions})
        aggregate(timed_actions, aggregate_fn)

    client._aggregate_action_queues = record
    def stop_after_six_chunks():
        deadline = time.time() + 120
        while len(received) < 6 and time.time() < deadline:
            time.sleep(0.1)
        client.shutdown_event.set()

    try:
        assert client.start()
        for target in (client.receive_actions, stop_after_six_chunks):
            threading.Thread(target=target, daemon=True).start()
        client.control_loop(TASK)  # on this thread, as LeRobot's client runs it: the sim renders here
    finally:
        client.stop()
        server.stop(grace=0).wait()
    assert len(received) >= 6, f"only {len(received)} chunks arrived"
    joined = 0
    for previous, new in zip(received, received[1:]):
        first = min(new)
        if first in previous:  # the new chunk was computed while the previous one still ran
            assert torch.equal(new[first], previous[first])  # FCI: it starts with the client's own next action
            later = [t for t in new if t in previous and t > first + 3]
            assert any(not torch.equal(new[t], previous[t]) for t in later) or not later  # then it replans
            joined += 1
    assert joined >= 3


def test_bad_requests_get_clear_errors_and_the_server_keeps_serving(tmp_path, checkpoint):
    port = free_port()
    server, _ = start_server(PolicyServerConfig(host="127.0.0.1", port=port, fps=25))
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = services_pb2_grpc.AsyncInferenceStub(channel)
    state = {"dtype": "float32", "shape": (10,), "names": [f"s{i}" for i in range(10)]}
    camera = {"dtype": "image", "shape": (IMAGE, IMAGE, 3), "names": ["height", "width", "channels"]}
    good = {"observation.state": state, "observation.images.external": camera, "observation.images.gripper": camera}

    def instruct(policy_type, features, rename_map=None):
        stub.Ready(services_pb2.Empty())
        spec = RemotePolicyConfig(policy_type, str(checkpoint), features, 8, "cpu", rename_map=rename_map or {})
        return stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(spec)))

    try:
        with pytest.raises(grpc.RpcError) as error:
            instruct("no_such_policy", good)
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "no_such_policy" in error.value.details()
        with pytest.raises(grpc.RpcError) as error:
            instruct("ctvam", {**good, "observation.state": {**state, "shape": (7,)}, "observation.images.side": camera})
        details = error.value.details()
        assert "(7,)" in details and "(10,)" in details and "observation.images.side" in details
        with pytest.raises(grpc.RpcError) as error:
            instruct("ctvam", {"observation.state": state, "observation.images.external": camera})
        assert "observation.images.gripper" in error.value.details()
        instruct("ctvam", good)  # the same server still serves a correct request
        side = {"observation.state": state, "observation.images.external": camera, "observation.images.side": camera}
        instruct("ctvam", side, rename_map={"observation.images.side": "observation.images.gripper"})
    finally:
        channel.close()
        server.stop(grace=0).wait()


@pytest.mark.timeout(240)
def test_ctvam_serve_and_lerobot_s_robot_client_run_an_episode_and_shut_down(tmp_path, checkpoint):
    port = free_port()
    # One torch thread each: two processes with two intra-op threads on two cores take seconds per chunk.
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    server_log = tmp_path / "server.log"
    with server_log.open("w") as out:
        serve = subprocess.Popen(
            [str(Path(sys.executable).with_name("ctvam-serve")), "--host=127.0.0.1", f"--port={port}", "--fps=25"],
            stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tmp_path, preexec_fn=default_sigint,  # logs to ./logs
        )  # fmt: skip
    results = tmp_path / "results.json"
    client = None
    try:
        # LeRobot's client gives up (exit code 0) when no server answers yet: start it once the server listens.
        wait_for_line(server_log, "CT-VAM policy server listening", serve, timeout_s=120)
        client = subprocess.Popen(
            [
                sys.executable, "-m", "lerobot.async_inference.robot_client", "--robot.type=fetch_sim",
                f"--robot.image_size={IMAGE}", "--robot.episode_length=10", f"--robot.results_path={results}",
                f"--robot.calibration_dir={tmp_path / 'calibration'}", f"--task={TASK}",
                f"--server_address=127.0.0.1:{port}", "--policy_type=ctvam", f"--pretrained_name_or_path={checkpoint}",
                "--policy_device=cpu", "--actions_per_chunk=8", "--chunk_size_threshold=0.5",
                "--aggregate_fn_name=latest_only", "--fps=25",
            ],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path,
            preexec_fn=default_sigint,
        )  # fmt: skip
        log = []
        for line in client.stdout:  # until the simulated robot has finished an episode
            log.append(line)
            if "fetch_sim episode 1 " in line:
                break
        assert "fetch_sim episode 1 " in "".join(log), "".join(log[-40:])
        client.send_signal(signal.SIGINT)  # how a user stops the client
        log += client.communicate(timeout=60)[0].splitlines(keepends=True)
        assert "Client stopped" in "".join(log), "".join(log[-40:])
        summary = json.loads(results.read_text())["summary"]  # written by the robot's disconnect
        assert summary["episodes"] >= 1 and summary["steps"] > summary["held_steps"]
    finally:
        if client is not None:
            client.kill()
        serve.send_signal(signal.SIGINT)
        serve.wait(timeout=30)
    assert serve.returncode == 0, server_log.read_text()[-3000:]
    assert "Error" not in server_log.read_text(), server_log.read_text()[-3000:]
