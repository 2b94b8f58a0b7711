"""Action chunks from an exported CT-VAM, with OpenVINO and numpy only (no torch, no LeRobot).

`ctvam-export` writes this file into its output folder beside the two graphs and `ctvam_export.json`:

    from ctvam_runner import CTVAMRunner          # with the export folder on sys.path
    runner = CTVAMRunner("ctvam_export")          # the folder ctvam-export wrote
    chunk = runner.predict_chunk(observation, task="push the block to the red target")
    # chunk: (H, action_dim) actions in the robot's units, index 0 for this observation's step
    next_chunk = runner.predict_chunk(observation, task=..., leftover=chunk[k:], pinned=d)

`observation` maps the checkpoint's keys (`runner.camera_keys`, `runner.state_key`) to numpy arrays: camera
frames as uint8 (S, S, 3) as cameras give them, or float (3, S, S) in [0, 1], at the trained size S =
`runner.image_size` (resize on the camera side), and the state in the robot's units. The joins of the
executing chunk's leftover are the policy's: "fci" (flow-consistent inpainting), "hard", "none". Call
`reset()` at an episode's start (the observation history starts again).

Everything here mirrors `CTVAMPolicy.predict_action_chunk` on the same weights: the preprocessor's frame
scaling and normalisation, the memory computed once per chunk, the Euler loop, the join and the
unnormalisation. `python ctvam_runner.py FOLDER` checks that on the machine at hand: it recomputes the
policy's chunks saved at export (`reference_chunks.npz`) and prints the largest gap per join.
"""

import functools
import json
import sys
from collections import deque
from pathlib import Path

import numpy as np
import openvino

JOINS = ("fci", "hard", "none")
PARITY_TOLERANCE = 1e-5
# An int8 folder's chunks match the export machine's to 1e-5 on that CPU; another instruction set (VNNI on
# AVX2 or AVX-512, AMX) quantizes the activations its own way, within the bound `auto` holds int8 to.
INT8_PARITY_TOLERANCE = 5e-2


@functools.cache
def openvino_core() -> openvino.Core:
    """One Core for every runner in the process, kept to its end: each Core's CPU plugin puts its own
    alternate signal stack on the thread and gives back the one it found when the Core goes, so Cores
    released in the order they were made leave the thread on a freed stack (the next signal: SIGSEGV)."""
    return openvino.Core()


class CTVAMRunner:
    def __init__(self, folder, num_threads: int | None = None):
        folder = Path(folder)
        spec_file = folder / "ctvam_export.json"
        if not spec_file.is_file():
            raise FileNotFoundError(f"{folder} is not a CT-VAM export: it has no ctvam_export.json (run ctvam-export).")
        spec = json.loads(spec_file.read_text())
        self.camera_keys: list[str] = spec["camera_keys"]
        self.state_key: str = spec["state_key"]
        self.tasks: list[str] = spec["tasks"]
        self.image_size: int = spec["image_size"]
        self.chunk_size: int = spec["chunk_size"]
        self.action_dim: int = spec["action_dim"]
        self.num_steps: int = spec["num_inference_steps"]
        self.noise_scale: float = spec["inference_noise_scale"]
        self.default_join: str = spec["inpainting"] if spec["inpainting"] in JOINS else "fci"
        self._affine = {key: (np.asarray(c, np.float32), np.asarray(s, np.float32)) for key, (c, s) in spec["affine"].items()}
        self._history = {key: deque(maxlen=spec["n_obs_steps"]) for key in (*self.camera_keys, self.state_key)}
        core = openvino_core()
        properties = {"INFERENCE_PRECISION_HINT": "f32"}
        if num_threads is not None:
            properties["INFERENCE_NUM_THREADS"] = num_threads
        self._encoder = core.compile_model(core.read_model(folder / "encoder.xml"), "CPU", properties)
        # One request for every velocity step: the chunk's memory K/V is bound to it once per chunk, in place.
        self._velocity = core.compile_model(core.read_model(folder / "velocity.xml"), "CPU", properties).create_infer_request()

    def reset(self) -> None:
        for history in self._history.values():
            history.clear()

    def normalise(self, key: str, values: np.ndarray) -> np.ndarray:
        center, scale = self._affine[key]
        return ((values - center) * scale).astype(np.float32)

    def unnormalise(self, key: str, values: np.ndarray) -> np.ndarray:
        center, scale = self._affine[key]
        return (values / scale + center).astype(np.float32)

    def _frame(self, key: str, frame) -> np.ndarray:
        frame = np.asarray(frame)
        s = self.image_size
        if frame.shape == (s, s, 3) and frame.dtype == np.uint8:
            frame = frame.transpose(2, 0, 1)
        if frame.shape != (3, s, s):
            raise ValueError(
                f"Camera '{key}' has shape {frame.shape}; this export takes ({s}, {s}, 3) uint8 or (3, {s}, {s}) float "
                f"frames in [0, 1] (resize to {s} x {s} on the camera side)."
            )
        if frame.dtype == np.uint8:
            frame = frame.astype(np.float32) / 255.0
        elif not np.issubdtype(frame.dtype, np.floating) or frame.min() < -1e-3 or frame.max() > 1 + 1e-3:
            raise ValueError(f"Camera '{key}' ({frame.dtype}) must be uint8 or float in [0, 1].")
        return self.normalise(key, frame.astype(np.float32))

    def _encoder_inputs(self, observation: dict, task: str) -> list[np.ndarray]:
        missing = [key for key in (*self.camera_keys, self.state_key) if key not in observation]
        if missing:
            raise KeyError(f"The observation is missing {missing}; it has {sorted(observation)}.")
        if task not in self.tasks:
            raise ValueError(f"Unknown task {task!r}. This CT-VAM export knows: {self.tasks}.")
        state = np.asarray(observation[self.state_key], dtype=np.float32)
        expected = self._affine[self.state_key][0].shape
        if state.shape != expected or not np.isfinite(state).all():
            raise ValueError(f"'{self.state_key}' must be {expected[0]} finite values, got shape {state.shape}.")
        current = {key: self._frame(key, observation[key]) for key in self.camera_keys}
        current[self.state_key] = self.normalise(self.state_key, state)
        stacked = []
        for key, history in self._history.items():
            history.append(current[key])
            while len(history) < history.maxlen:  # the first frame fills the history at episode start
                history.appendleft(current[key])
            stacked.append(np.stack(history)[None])
        return [*stacked, np.array([self.tasks.index(task)], dtype=np.int64)]

    def predict_chunk(
        self,
        observation: dict,
        task: str,
        leftover: np.ndarray | None = None,
        pinned: int | None = None,
        join: str | None = None,
        noise: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """(H, action_dim) actions in the robot's units.

        leftover: the executing chunk's actions not yet executed (robot units, as this method returned
            them), index 0 for this observation's step. pinned: how many of them execute while this chunk
            is computed (default: all); the new chunk starts with exactly those ("fci", "hard").
        noise: (H, action_dim) in [-1, 1], scaled by the checkpoint's `inference_noise_scale` into the
            flow's starting point (default: drawn from `rng`)."""
        join = join or self.default_join
        if join not in JOINS:
            raise ValueError(f"Unknown join {join!r}; this runner has {list(JOINS)}.")
        shape = (self.chunk_size, self.action_dim)
        if noise is None:
            noise = (rng or np.random.default_rng()).uniform(-1.0, 1.0, shape)
        noise = np.asarray(noise, dtype=np.float32)
        if noise.shape != shape:
            raise ValueError(f"noise has shape {noise.shape}; expected {shape}.")
        noise = self.noise_scale * noise
        memory = list(self._encoder(self._encoder_inputs(observation, task), share_inputs=True).values())
        for i, array in enumerate(memory, start=2):
            self._velocity.set_input_tensor(i, openvino.Tensor(array, shared_memory=True))
        overlap = None
        if leftover is not None and join != "none" and len(leftover):
            leftover = np.asarray(leftover, dtype=np.float32)
            if leftover.ndim != 2 or leftover.shape[1] != self.action_dim or not np.isfinite(leftover).all():
                raise ValueError(f"leftover must be finite (T, {self.action_dim}) actions, got shape {leftover.shape}.")
            k = min(max(len(leftover) if pinned is None else int(pinned), 1), len(leftover), self.chunk_size)
            overlap = self.normalise("action", leftover[:k])
        a = noise[None].copy()

        def constrain(tau: float) -> None:
            if overlap is not None:
                k = len(overlap)
                a[0, :k] = overlap if join == "hard" else (1 - tau) * noise[:k] + tau * overlap

        constrain(0.0)
        for i in range(self.num_steps):
            tau = np.full((1,), i / self.num_steps, dtype=np.float32)
            self._velocity.set_input_tensor(0, openvino.Tensor(a, shared_memory=True))
            self._velocity.set_input_tensor(1, openvino.Tensor(tau, shared_memory=True))
            self._velocity.infer()
            a = a + self._velocity.get_output_tensor(0).data / self.num_steps
            constrain((i + 1) / self.num_steps)
        return self.unnormalise("action", a[0])


def check(folder) -> dict[str, float]:
    """The largest |this runner - the policy| (normalised actions) over the chunks saved at export: a first
    chunk, then one per join from that chunk's actions 2.. with 2 of them pinned."""
    folder = Path(folder)
    runner = CTVAMRunner(folder)
    saved = np.load(folder / "reference_chunks.npz")
    observations = [
        {key: saved[f"{i}/{key}"] for key in (*runner.camera_keys, runner.state_key)} for i in range(2)
    ]
    task, noise, leftover = runner.tasks[int(saved["task_id"])], saved["noise"], saved["leftover"]
    scale = runner._affine["action"][1]
    gaps = {"first chunk": runner.predict_chunk(observations[0], task, noise=noise) - saved["first chunk"]}
    for join in JOINS:
        chunk = runner.predict_chunk(observations[1], task, leftover=leftover, pinned=2, join=join, noise=noise)
        gaps[join] = chunk - saved[join]
    return {name: float(np.abs(gap * scale).max()) for name, gap in gaps.items()}


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)
    gaps = check(folder)
    int8 = json.loads((folder / "ctvam_export.json").read_text()).get("weights") == "int8"
    tolerance = INT8_PARITY_TOLERANCE if int8 else PARITY_TOLERANCE
    print("largest |runner - policy| over a chunk (normalised actions): " + ", ".join(f"{k} {v:.2e}" for k, v in gaps.items()))
    sys.exit(0 if max(gaps.values()) <= tolerance else f"the runner differs from the policy by more than {tolerance}")
