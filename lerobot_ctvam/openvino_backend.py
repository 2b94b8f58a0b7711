"""OpenVINO inference (`--policy.inference_backend=openvino` or `openvino_bf16`), CPU only.

The model's own split is kept: the encoder part (backbone, fusion, memory K/V) becomes one compiled
OpenVINO model that runs once per chunk, one velocity step another that runs N_FE times; the Euler loop
and the FCI/RTC overlap stay in Python (`CTVAM.sample` calls `encode` and `velocity` of this object).
The graphs are converted from the torch model's current weights on first use, once per input shape.
"""

import logging
import time
import warnings
from collections.abc import Callable

import torch
from torch import Tensor, nn
from transformers.utils import logging as hf_logging

from lerobot_ctvam.model import CTVAM, Observation
from lerobot_ctvam.tars import KV, MEMORY_STREAMS

logger = logging.getLogger(__name__)

PRECISIONS = {"openvino": "f32", "openvino_bf16": "bf16"}


def flatten_memory(memory: list[dict[str, KV]]) -> tuple[Tensor, ...]:
    return tuple(t for layer in memory for stream in MEMORY_STREAMS for t in layer[stream])


def unflatten_memory(flat: tuple[Tensor, ...]) -> list[dict[str, KV]]:
    per_layer = 2 * len(MEMORY_STREAMS)
    return [
        {s: (flat[i + 2 * j], flat[i + 2 * j + 1]) for j, s in enumerate(MEMORY_STREAMS)}
        for i in range(0, len(flat), per_layer)
    ]


class _Encoder(nn.Module):
    """encode() with tensor inputs and a flat tuple of K/V outputs, as OpenVINO's converter needs."""

    def __init__(self, model: CTVAM, two_views: bool):
        super().__init__()
        self.model = model
        self.two_views = two_views

    def forward(self, primary: Tensor, *rest: Tensor) -> tuple[Tensor, ...]:
        """(primary, wrist, state, task_id), or (primary, state, task_id) for one camera."""
        wrist, state, task_id = rest if self.two_views else (None, *rest)
        obs = Observation(primary=primary, wrist=wrist, state=state, task_id=task_id)
        return flatten_memory(self.model.encode(obs))


class _Velocity(nn.Module):
    def __init__(self, model: CTVAM):
        super().__init__()
        self.model = model

    def forward(self, noised_actions: Tensor, tau: Tensor, *memory: Tensor) -> Tensor:
        return self.model.velocity(noised_actions, tau, unflatten_memory(memory))


def _openvino():
    try:
        import openvino
    except ImportError as error:
        raise ImportError(
            "inference_backend='openvino' needs OpenVINO: pip install 'lerobot_policy_ctvam[openvino]' "
            "(or pip install openvino)."
        ) from error
    return openvino


class OpenVINOCTVAM:
    """`encode` and `velocity` of a CTVAM, run by OpenVINO's CPU plugin at the given precision."""

    def __init__(self, model: CTVAM, precision: str):
        capabilities = _openvino().Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        if precision == "bf16" and "BF16" not in capabilities:
            raise RuntimeError(
                "inference_backend='openvino_bf16': this CPU has no bf16 instructions (OpenVINO's "
                f"OPTIMIZATION_CAPABILITIES: {capabilities}); use inference_backend='openvino' (fp32)."
            )
        self.model = model.eval()
        # One OpenVINO thread per torch intra-op thread, so OMP_NUM_THREADS=1 deployments stay on one core.
        self.properties = {"INFERENCE_PRECISION_HINT": precision, "INFERENCE_NUM_THREADS": torch.get_num_threads()}
        self._compiled: dict[tuple, object] = {}
        self.startup_s = 0.0  # conversion and compilation time so far

    def _compile(self, key: tuple, make_module: Callable[[], nn.Module], inputs: tuple):
        """The compiled graph for `key`; the wrapper module is only built when it must be converted."""
        if key not in self._compiled:
            module = make_module()
            ov = _openvino()
            start = time.perf_counter()
            verbosity = hf_logging.get_verbosity()
            hf_logging.set_verbosity_error()  # tracing touches DINOv3's loss_type, which transformers notes
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # the tracer's notes on shape checks and deprecated calls
                    graph = ov.convert_model(module, example_input=inputs)
            finally:
                hf_logging.set_verbosity(verbosity)
            self._compiled[key] = ov.compile_model(graph, "CPU", self.properties)
            self.startup_s += time.perf_counter() - start
            logger.info("CT-VAM: %s converted to OpenVINO in %.1f s", key[0], time.perf_counter() - start)
        return self._compiled[key]

    @staticmethod
    def _run(compiled, inputs: tuple[Tensor, ...]) -> list[Tensor]:
        outputs = compiled([t.contiguous().numpy() for t in inputs])
        return [torch.from_numpy(outputs[i]) for i in range(len(outputs))]

    def encode(self, obs: Observation) -> list[dict[str, KV]]:
        two_views = obs.wrist is not None
        inputs = (obs.primary, *([obs.wrist] if two_views else []), obs.state, obs.task_id)  # no None inputs
        key = ("encoder", *(tuple(t.shape) for t in inputs))
        compiled = self._compile(key, lambda: _Encoder(self.model, two_views), inputs)
        return unflatten_memory(tuple(self._run(compiled, inputs)))

    def velocity(self, noised_actions: Tensor, tau: Tensor, memory: list[dict[str, KV]]) -> Tensor:
        inputs = (noised_actions, tau, *flatten_memory(memory))
        key = ("velocity step", *(tuple(t.shape) for t in inputs))
        return self._run(self._compile(key, lambda: _Velocity(self.model), inputs), inputs)[0]
