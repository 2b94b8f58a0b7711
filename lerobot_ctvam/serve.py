"""ctvam-serve: LeRobot's async policy server with CT-VAM in it, FCI over the network.

LeRobot's server (`lerobot.async_inference.policy_server`) loads only the types in its
`SUPPORTED_POLICIES` list and its `__main__` imports no plugin. This adds ``ctvam`` to the list and
serves a subclass with two changes: CT-VAM's chunk call gets the actions of the previous chunk that the
client has not executed yet (`prev_chunk_left_over`, with the measured inference delay), so the
configured inpainting (FCI by default) joins chunks as it does in-process; and a request that cannot be
served (an unknown policy type, features the checkpoint was not trained on) is answered with an
INVALID_ARGUMENT error naming what is wrong, while the server keeps serving.

Run the client with ``--aggregate_fn_name=latest_only``: the new chunk already starts with the leftover,
so blending old and new actions (weighted_average) would only mix two plans after the join::

    ctvam-serve --host=127.0.0.1 --port=8080
    python -m lerobot.async_inference.robot_client --robot.type=fetch_sim --task="push the block to the red target" \\
        --server_address=127.0.0.1:8080 --policy_type=ctvam --pretrained_name_or_path=outputs/main_job/train/checkpoints/last/pretrained_model \\
        --policy_device=cpu --actions_per_chunk=8 --chunk_size_threshold=0.5 --aggregate_fn_name=latest_only --fps=25
"""

import logging
import math
import time
from collections import deque
from concurrent import futures

import draccus
import grpc
from lerobot.async_inference import constants
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.processor import RenameObservationsProcessorStep
from lerobot.transport import services_pb2_grpc
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE
from torch import Tensor

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

if "ctvam" not in constants.SUPPORTED_POLICIES:
    constants.SUPPORTED_POLICIES.append("ctvam")  # the list LeRobot's server checks (the same object)

LATENCY_WINDOW = 5  # inference latencies the delay estimate looks back on


class CTVAMPolicyServer(PolicyServer):
    def __init__(self, config: PolicyServerConfig):
        super().__init__(config)
        self._forget_chunks()

    def _reset_server(self) -> None:
        """A new client: no chunk of the last one's is left over."""
        super()._reset_server()
        self._forget_chunks()
        if self.policy is not None:
            self.policy.reset()

    def _forget_chunks(self) -> None:
        self._sent: tuple[int, Tensor] | None = None  # (timestep of its first action, normalised actions sent)
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        try:
            answer = super().SendPolicyInstructions(request, context)
            self._check_features()
        except (ValueError, TypeError, KeyError, OSError) as error:
            self.logger.error(f"Refused the policy instructions: {error}")
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
        return answer

    def _check_features(self) -> None:
        """The client's robot must give what the checkpoint was trained on (same keys, state size)."""
        expected = self.policy.config.input_features
        renames = next((s.rename_map for s in self.preprocessor.steps if isinstance(s, RenameObservationsProcessorStep)), {})
        offered = {renames.get(key, key): feature for key, feature in self.lerobot_features.items()}
        missing = sorted(key for key in expected if key.startswith((OBS_IMAGES, OBS_STATE)) and key not in offered)
        unknown = sorted(key for key in offered if key.startswith(OBS_IMAGES) and key not in expected)
        problems = [f"missing {missing}"] if missing else []
        problems += [f"cameras the policy does not know {unknown}"] if unknown else []
        if OBS_STATE in offered and OBS_STATE in expected:
            got, want = tuple(offered[OBS_STATE]["shape"]), tuple(expected[OBS_STATE].shape)
            if got != want:
                problems.append(f"'{OBS_STATE}' of shape {got}, trained on {want}")
        if problems:
            self.policy = None
            raise ValueError(
                f"The robot's features do not match the checkpoint {self.policy_type!r}: {'; '.join(problems)}. "
                f"The policy was trained on {sorted(expected)}; use the client's rename_map for other camera names."
            )

    def _predict_action_chunk(self, observation_t):
        self._timestep = observation_t.get_timestep()  # _get_action_chunk is not given it
        return super()._predict_action_chunk(observation_t)

    def _get_action_chunk(self, observation: dict[str, Tensor]) -> Tensor:
        if not isinstance(self.policy, CTVAMPolicy):
            return super()._get_action_chunk(observation)
        leftover = None
        if self._sent is not None:
            first, actions = self._sent
            offset = self._timestep - first
            if 0 <= offset < actions.shape[1]:
                leftover = actions[:, offset:]  # the client still holds these, for this timestep on
        # Actions the client executes while this chunk is computed (None before the first measurement:
        # the whole leftover is kept).
        delay = math.ceil(max(self._latencies) / self.config.environment_dt) if self._latencies else None
        start = time.perf_counter()
        chunk = self.policy.predict_action_chunk(observation, prev_chunk_left_over=leftover, inference_delay=delay)
        self._latencies.append(time.perf_counter() - start)
        chunk = chunk[:, : self.actions_per_chunk]
        self._sent = (self._timestep, chunk)
        return chunk


def start_server(config: PolicyServerConfig, max_workers: int = 4) -> tuple[grpc.Server, CTVAMPolicyServer]:
    """Start serving on config.host:config.port; returns the gRPC server (call .stop()) and the servicer."""
    servicer = CTVAMPolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    if server.add_insecure_port(f"{config.host}:{config.port}") == 0:
        raise OSError(f"ctvam-serve cannot listen on {config.host}:{config.port} (in use, or not an address here).")
    server.start()
    servicer.logger.info(f"CT-VAM policy server listening on {config.host}:{config.port}")
    return server, servicer


@draccus.wrap()
def serve(config: PolicyServerConfig) -> None:
    server, _ = start_server(config)
    try:
        server.wait_for_termination()
    except KeyboardInterrupt:
        logging.info("ctvam-serve: stopping")
    finally:
        server.stop(grace=1.0).wait()


def main() -> None:
    serve()


if __name__ == "__main__":
    main()
