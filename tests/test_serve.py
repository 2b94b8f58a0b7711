"""ctvam-serve: LeRobot's policy server and robot client with CT-VAM and the simulated robot, on 127.0.0.1."""

import pickle
import socket
import threading
import time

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
