"""OpenVINO inference (`--policy.inference_backend=openvino`, `openvino_bf16` or `openvino_int8`, or chosen by
`auto`), CPU only.

The model's own split is kept: the encoder part (backbone, fusion, memory K/V) becomes one compiled
OpenVINO model that runs once per chunk, one velocity step another that runs N_FE times; the Euler loop
and the FCI/RTC overlap stay in Python (`CTVAM.sample` calls `encode` and `velocity` of this object). The
chunk's memory K/V (5.7 MB for the paper preset) is bound to the velocity graph's inference request once per
chunk, in place; each step then hands over only the noised actions and the flow time (copying the memory
into the graph at every step cost the paper preset's chunk 2-7%, docs/benchmarks.md).
The graphs are converted from the torch model's current weights on first use, once per input shape, and
kept as OpenVINO IR (XML + weights, no code) under $HF_LEROBOT_HOME/ctvam_openvino, keyed by a digest of
the weights, the config and the code and library versions that make the graph: a later process with the
same checkpoint compiles the saved IR instead of tracing the torch model again (the tracing is most of
the start-up).
"""

import contextlib
import functools
import hashlib
import importlib
import logging
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
import transformers
from lerobot.utils import constants
from torch import Tensor, nn
from transformers.utils import logging as hf_logging

from lerobot_ctvam.nn.model import CTVAM, Observation
from lerobot_ctvam.nn.tars import KV, MEMORY_STREAMS

logger = logging.getLogger(__name__)

PRECISIONS = {"openvino": "f32", "openvino_bf16": "bf16", "openvino_int8": "int8"}


def flatten_memory(memory: list[dict[str, KV]]) -> tuple[Tensor, ...]:
    return tuple(t for layer in memory for stream in MEMORY_STREAMS for t in layer[stream])


def unflatten_memory(flat: tuple[Tensor, ...]) -> list[dict[str, KV]]:
    per_layer = 2 * len(MEMORY_STREAMS)
    return [
        {s: (flat[i + 2 * j], flat[i + 2 * j + 1]) for j, s in enumerate(MEMORY_STREAMS)}
        for i in range(0, len(flat), per_layer)
    ]


def encoder_inputs(obs: Observation) -> tuple[Tensor, ...]:
    """The encoder graph's inputs, in `_Encoder.forward`'s order: no None for a missing wrist camera."""
    return (obs.primary, *([obs.wrist] if obs.wrist is not None else []), obs.state, obs.task_id)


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


def compress_to_int8(graph):
    """NNCF's data-free int8 weight compression (asymmetric, per output channel) of an fp32 graph."""
    try:
        # nncf imports torch's C++ extension helper, which warns that this machine has no CUDA
        logging.getLogger("torch.utils.cpp_extension").setLevel(logging.ERROR)
        import nncf
    except ImportError as error:
        raise ImportError(
            "inference_backend='openvino_int8' needs NNCF to compress the graphs once: pip install "
            "'lerobot_policy_ctvam[openvino]' (or pip install nncf)."
        ) from error
    # Its per-layer bit-width table (not nncf.set_log_level: that also sets the level of every handler on
    # its logger, the host application's among them).
    logging.getLogger("nncf").setLevel(logging.ERROR)
    with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):  # its progress bar: seconds, once
        return nncf.compress_weights(graph, mode=nncf.CompressWeightsMode.INT8_ASYM)


@functools.cache
def openvino_core():
    """The process's one OpenVINO Core, kept to its end. Each Core's CPU plugin puts its own alternate signal
    stack on the thread and gives back the one it found when the Core goes: Cores released in the order they
    were made (`openvino.compile_model` makes one per call) leave the thread on a freed stack, and the next
    signal, Ctrl-C among them, kills the process with SIGSEGV."""
    return _openvino().Core()


def cpu_capabilities() -> list[str] | None:
    """OpenVINO's CPU OPTIMIZATION_CAPABILITIES (e.g. FP32, BF16, INT8); None where OpenVINO is not installed."""
    try:
        import openvino  # noqa: F401
    except ImportError:
        return None
    return list(openvino_core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


# The modules whose code defines the converted graphs: a change to any of them makes new graphs.
GRAPH_MODULES = ("nn.model", "nn.tars", "nn.fusion", "nn.backbone", "sampling.flow", "runtime.openvino_backend")


def graph_cache_root() -> Path:
    """Where converted graphs are kept between processes (LeRobot's home, as its datasets and hub cache)."""
    return constants.HF_LEROBOT_HOME / "ctvam_openvino"


def graph_key(model: CTVAM) -> str:
    """A digest of everything the converted graphs depend on: weights, config, code, library versions. Not
    the precision: the saved graphs are fp32, and bf16 is a compilation setting of the same graphs."""
    digest = hashlib.sha256()
    versions = (torch.__version__, transformers.__version__, _openvino().__version__)
    for part in (repr(model.config), *versions):
        digest.update(part.encode())
    for name in GRAPH_MODULES:
        digest.update(Path(importlib.import_module(f"lerobot_ctvam.{name}").__file__).read_bytes())
    digest.update(weights_digest(model).encode())
    return digest.hexdigest()[:32]


def weights_digest(model: nn.Module) -> str:
    """A digest of a model's weights alone (names, dtypes, shapes, values).

    Kept on the model and computed again only when a tensor was replaced or written in place (torch bumps
    a tensor's version at every in-place write: optimizer steps, load_state_dict): `auto` builds up to three
    backends and reads the int8 check, and hashing the paper preset's weights takes about 0.3 s each time."""
    state = model.state_dict()
    versions = tuple((name, tensor.data_ptr(), tensor._version) for name, tensor in state.items())
    kept = getattr(model, "_weights_digest", None)
    if kept is not None and kept[0] == versions:
        return kept[1]
    digest = hashlib.sha256()
    for name, tensor in state.items():
        digest.update(f"{name} {tensor.dtype} {tuple(tensor.shape)}".encode())
        digest.update(tensor.detach().cpu().reshape(-1).contiguous().view(torch.uint8).numpy())
    model._weights_digest = (versions, digest.hexdigest())
    return digest.hexdigest()


class OpenVINOCTVAM:
    """`encode` and `velocity` of a CTVAM, run by OpenVINO's CPU plugin at the given precision.

    cache_dir: where the converted graphs of these weights are saved and looked up (None: not kept)."""

    def __init__(self, model: CTVAM, precision: str, cache_dir: Path | None = None):
        """precision: "f32", "bf16" or "int8" (int8 weights, activations quantized at run time)."""
        _openvino()  # the install hint where OpenVINO is missing
        capabilities = cpu_capabilities()
        if precision == "bf16" and "BF16" not in capabilities:
            raise RuntimeError(
                "inference_backend='openvino_bf16': this CPU has no bf16 instructions (OpenVINO's "
                f"OPTIMIZATION_CAPABILITIES: {capabilities}); use inference_backend='openvino' (fp32)."
            )
        self.model = model.eval()
        # One OpenVINO thread per torch intra-op thread, so OMP_NUM_THREADS=1 deployments stay on one core.
        hint = "f32" if precision == "int8" else precision  # int8 is in the graph's weights, not a hint
        self.properties = {"INFERENCE_PRECISION_HINT": hint, "INFERENCE_NUM_THREADS": torch.get_num_threads()}
        self.precision = precision
        self.cache_dir = cache_dir
        self._graph_dir: Path | None = None  # cache_dir / graph_key(...), computed at the first compilation
        self._compiled: dict[tuple, object] = {}
        self._velocity_requests: dict[tuple, object] = {}
        self._bound_memory: tuple[tuple, list[dict[str, KV]], list] | None = None  # (key, memory, its arrays)
        self.startup_s = 0.0  # conversion (or IR loading) and compilation time so far
        self.converted = 0  # graphs traced from the torch model (not loaded from the cache)

    def _saved_graph(self, key: tuple, int8: bool) -> Path | None:
        """The IR file of `key` for these weights (it may not exist yet); None without a cache."""
        if self.cache_dir is None:
            return None
        if self._graph_dir is None:
            self._graph_dir = self.cache_dir / graph_key(self.model)
        shapes = hashlib.sha256(repr(key[1:]).encode()).hexdigest()[:16]  # the input shapes, in a short name
        return self._graph_dir / f"{key[0].replace(' ', '_')}-{shapes}{'-int8' if int8 else ''}.xml"

    def _convert(self, make_module: Callable[[], nn.Module], inputs: tuple):
        module = make_module()
        verbosity = hf_logging.get_verbosity()
        hf_logging.set_verbosity_error()  # tracing touches DINOv3's loss_type, which transformers notes
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the tracer's notes on shape checks and deprecated calls
                graph = _openvino().convert_model(module, example_input=inputs)
        finally:
            hf_logging.set_verbosity(verbosity)
        self.converted += 1
        return graph

    @staticmethod
    def _save(graph, path: Path) -> None:
        """Write the IR so that a reader never sees half of it: the weights first, the XML last."""
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name(f".{path.stem}.{os.getpid()}.xml")
            _openvino().save_model(graph, partial, compress_to_fp16=False)
            os.replace(partial.with_suffix(".bin"), path.with_suffix(".bin"))
            os.replace(partial, path)
        except OSError as error:  # a read-only home: run without keeping the graphs
            logger.warning(
                "CT-VAM: cannot keep the OpenVINO graph in %s (%s); it is converted again next time.", path.parent, error
            )

    def _graph(self, key: tuple, make_module: Callable[[], nn.Module], inputs: tuple, int8: bool):
        """(graph, where it came from) for `key`: the saved IR if these weights were converted before, else
        traced from the torch model (the wrapper module is only built then), or the fp32 graph compressed to
        int8, and saved."""
        saved = self._saved_graph(key, int8)
        if saved is not None and saved.is_file():
            return openvino_core().read_model(saved), f"loaded from {saved.parent}"
        if int8:
            graph, source = self._graph(key, make_module, inputs, int8=False)
            graph, source = compress_to_int8(graph), f"{source}, its weights compressed to int8"
        else:
            graph, source = self._convert(make_module, inputs), "converted to OpenVINO"
        if saved is not None:
            self._save(graph, saved)
        return graph, source

    def _compile(self, key: tuple, make_module: Callable[[], nn.Module], inputs: tuple):
        """The compiled graph for `key` at this backend's precision."""
        if key not in self._compiled:
            start = time.perf_counter()
            graph, source = self._graph(key, make_module, inputs, self.precision == "int8")
            self._compiled[key] = openvino_core().compile_model(graph, "CPU", self.properties)
            self.startup_s += time.perf_counter() - start
            logger.info("CT-VAM: %s %s in %.1f s", key[0], source, time.perf_counter() - start)
        return self._compiled[key]

    @staticmethod
    def _run(compiled, inputs: tuple[Tensor, ...]) -> list[Tensor]:
        # Inputs read in place; outputs copied, since the memory outlives the next call's buffers.
        outputs = compiled([t.contiguous().numpy() for t in inputs], share_inputs=True)
        return [torch.from_numpy(outputs[i]) for i in range(len(outputs))]

    def export(self, obs: Observation, out_dir: Path) -> None:
        """Write the two graphs for `obs`'s shapes (batch 1 on an onboard computer) as OpenVINO IR:
        out_dir/encoder.xml (+ .bin) and out_dir/velocity.xml, fp32 weights, or int8 at precision int8
        (`ctvam-export`)."""
        with torch.no_grad():
            memory = flatten_memory(self.model.encode(obs))
        actions = torch.zeros(obs.state.shape[0], self.model.config.chunk_size, self.model.action_dim)
        graphs = {
            "encoder": (lambda: _Encoder(self.model, obs.wrist is not None), encoder_inputs(obs)),
            "velocity": (lambda: _Velocity(self.model), (actions, torch.zeros(obs.state.shape[0]), *memory)),
        }
        for name, (make_module, inputs) in graphs.items():
            key = (name, *(tuple(t.shape) for t in inputs))
            graph, _ = self._graph(key, make_module, inputs, self.precision == "int8")
            _openvino().save_model(graph, out_dir / f"{name}.xml", compress_to_fp16=False)

    def encode(self, obs: Observation) -> list[dict[str, KV]]:
        inputs = encoder_inputs(obs)
        key = ("encoder", *(tuple(t.shape) for t in inputs))
        compiled = self._compile(key, lambda: _Encoder(self.model, obs.wrist is not None), inputs)
        return unflatten_memory(tuple(self._run(compiled, inputs)))

    def velocity(self, noised_actions: Tensor, tau: Tensor, memory: list[dict[str, KV]]) -> Tensor:
        # One graph for every join: a flow time per action (the trained join gives its prefix tau = 1). A
        # second shape would be converted at the first chunk that needs it, seconds in the middle of a rollout.
        if tau.dim() == 1:
            tau = tau[:, None].expand(-1, noised_actions.shape[1])
        inputs = (noised_actions, tau, *flatten_memory(memory))
        key = ("velocity step", *(tuple(t.shape) for t in inputs))
        request = self._velocity_request(key, inputs, memory)
        step = [t.contiguous().numpy() for t in (noised_actions, tau)]  # alive until infer() returns
        for i, array in enumerate(step):
            request.set_input_tensor(i, _openvino().Tensor(array, shared_memory=True))
        request.infer()
        return torch.from_numpy(request.get_output_tensor(0).data.copy())

    def _velocity_request(self, key: tuple, inputs: tuple[Tensor, ...], memory: list[dict[str, KV]]):
        """The velocity graph's inference request for `key`, with `memory` bound to it in place (once per
        chunk: the Euler steps of one chunk share its memory object)."""
        if key not in self._velocity_requests:
            self._velocity_requests[key] = self._compile(key, lambda: _Velocity(self.model), inputs).create_infer_request()
        request = self._velocity_requests[key]
        if self._bound_memory is None or self._bound_memory[0] != key or self._bound_memory[1] is not memory:
            arrays = [t.contiguous().numpy() for t in inputs[2:]]  # kept with the binding: OpenVINO reads them in place
            for i, array in enumerate(arrays, start=2):
                request.set_input_tensor(i, _openvino().Tensor(array, shared_memory=True))
            self._bound_memory = (key, memory, arrays)
        return request
