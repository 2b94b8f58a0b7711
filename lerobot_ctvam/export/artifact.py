"""Write an export folder from a checkpoint, and check its runner against the policy.

The folder holds:

* ``encoder.xml``/``.bin`` (fp32 weights, or int8 with ``--weights=int8``): the observation (cameras ImageNet-normalised, the normalised state, the task id;
  n_obs_steps frames each, batch 1) to the decoder's memory K/V, once per chunk;
* ``velocity.xml``/``.bin``: one Euler step's velocity from the noised chunk, the flow time and the memory;
* ``ctvam_export.json``: keys, sizes, the task vocabulary, the Euler steps, the default join, and each
  normalised key's affine map (center, scale) from the checkpoint's processors;
* ``ctvam_runner.py``: the loop around them (numpy and OpenVINO only), `export.ctvam_runner`;
* ``reference_chunks.npz``: the policy's own chunks on two observations, for the runner's check on the
  robot (``python ctvam_runner.py FOLDER``).
"""

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.utils import prepare_observation_for_inference
from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.nn.model import Observation
from lerobot_ctvam.runtime import int8_success
from lerobot_ctvam.runtime.openvino_backend import OpenVINOCTVAM

RUNNER = Path(__file__).with_name("ctvam_runner.py")  # copied as is: it imports numpy and OpenVINO only
# LeRobot's normalisations are affine: normalised = (x - center) * scale. The statistics that bound the
# [-1, 1] range of each mode (NormalizerProcessorStep._apply_transform).
RANGE_STATS = {NormalizationMode.MIN_MAX: ("min", "max"), NormalizationMode.QUANTILES: ("q01", "q99"),
               NormalizationMode.QUANTILE10: ("q10", "q90")}  # fmt: skip


def affine_map(step: NormalizerProcessorStep | UnnormalizerProcessorStep, key: str) -> tuple[list, list]:
    """(center, scale) of `key` under the processor step's normalisation mode and statistics."""
    mode = step.norm_map.get(step.features[key].type, NormalizationMode.IDENTITY)
    stats = {name: torch.as_tensor(value).double() for name, value in (step.stats or {}).get(key, {}).items()}
    if mode is NormalizationMode.IDENTITY:
        shape = step.features[key].shape
        return torch.zeros(shape).tolist(), torch.ones(shape).tolist()
    if mode is NormalizationMode.MEAN_STD:
        return stats["mean"].tolist(), (1 / (stats["std"] + step.eps)).tolist()
    if mode in RANGE_STATS:
        low, high = (stats[name] for name in RANGE_STATS[mode])
        span = torch.where(high == low, torch.full_like(high, step.eps), high - low)
        return (low + span / 2).tolist(), (2 / span).tolist()
    raise ValueError(f"ctvam-export: the normalisation mode {mode} of '{key}' is not supported.")


def export_policy(policy_path: Path, output: Path, int8: bool = False) -> Path:
    """Write the export folder of the checkpoint at `policy_path` into `output`; int8: graphs with int8
    weights, for a checkpoint whose int8 success check passed (`ctvam-bench int8-check`)."""
    config = PreTrainedConfig.from_pretrained(policy_path)
    # The reference chunks from the graphs the folder holds: eager fp32 (which the runner's fp32 graphs
    # match to 1e-5) or OpenVINO int8, whatever backend the checkpoint names (`auto` may take bf16 or int8).
    config.inference_backend = "openvino_int8" if int8 else "torch"
    policy = CTVAMPolicy.from_pretrained(policy_path, config=config).eval()
    if int8:
        passed, why = int8_success.verdict(int8_success.read(policy_path), policy.model)
        if not passed:
            raise ValueError(f"ctvam-export --weights=int8: {why}. Run ctvam-bench int8-check --policy.path={policy_path} first.")
    pre, post = make_pre_post_processors(config, pretrained_path=str(policy_path))
    (normalizer,) = (s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    (unnormalizer,) = (s for s in post.steps if isinstance(s, UnnormalizerProcessorStep))
    cameras = [k for k in (policy.primary_key, policy.wrist_key) if k is not None]
    output.mkdir(parents=True, exist_ok=True)
    size, t = config.image_size, config.n_obs_steps
    image = torch.zeros(1, t, 3, size, size)
    example = Observation(
        primary=image, wrist=image if policy.wrist_key else None, state=torch.zeros(1, t, policy.state_dim),
        task_id=torch.zeros(1, dtype=torch.long),
    )  # fmt: skip
    OpenVINOCTVAM(policy.model, "int8" if int8 else "f32").export(example, output)
    affine = {key: affine_map(normalizer, key) for key in (*cameras, OBS_STATE)}
    affine[ACTION] = affine_map(unnormalizer, ACTION)
    spec = {
        "camera_keys": cameras, "state_key": OBS_STATE, "tasks": list(config.tasks), "image_size": size,
        "n_obs_steps": t, "chunk_size": config.chunk_size, "action_dim": policy.action_dim,
        "num_inference_steps": config.num_inference_steps,
        "inference_noise_scale": config.inference_noise_scale, "inpainting": config.inpainting, "affine": affine,
        "weights": "int8" if int8 else "fp32", "source": str(policy_path),
    }  # fmt: skip
    (output / "ctvam_export.json").write_text(json.dumps(spec, indent=1))
    shutil.copyfile(RUNNER, output / "ctvam_runner.py")
    write_reference_chunks(policy, pre, post, spec, output / "reference_chunks.npz")
    return output


def reference_observation(spec: dict, seed: int) -> dict[str, np.ndarray]:
    """A robot-side observation: uint8 (S, S, 3) frames and a state near the training statistics."""
    rng = np.random.default_rng(seed)
    s = spec["image_size"]
    observation = {key: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for key in spec["camera_keys"]}
    center, scale = (np.asarray(v, np.float32) for v in spec["affine"][OBS_STATE])
    observation[OBS_STATE] = center + rng.standard_normal(center.shape).astype(np.float32) / scale
    return observation


@torch.no_grad()
def write_reference_chunks(policy: CTVAMPolicy, pre, post, spec: dict, path: Path) -> None:
    """The policy's chunks through LeRobot's pipeline (as lerobot-rollout runs it) for the runner's check
    (`ctvam_runner.check`): a first chunk, then each join from its actions 2.., 2 pinned, on a second
    observation, all from the same noise."""
    task_id, h, d = 0, spec["chunk_size"], spec["action_dim"]
    noise = np.random.default_rng(0).uniform(-1, 1, (h, d)).astype(np.float32)
    observations = [reference_observation(spec, seed) for seed in (1, 2)]

    def chunk(observation: dict, **join) -> np.ndarray:
        raw = {k: v.copy() for k, v in observation.items()}
        batch = prepare_observation_for_inference(raw, torch.device("cpu"), spec["tasks"][task_id])
        normalised = policy.predict_action_chunk(pre(batch), noise=torch.from_numpy(noise)[None], **join)
        return post(normalised)[0].numpy()

    policy.reset()
    saved = {"first chunk": chunk(observations[0])}
    leftover = saved["first chunk"][2:]
    center, scale = (np.asarray(v, np.float32) for v in spec["affine"][ACTION])
    normalised = torch.from_numpy((leftover - center) * scale)
    for join in ("fci", "hard", "none"):
        saved[join] = chunk(observations[1], prev_chunk_left_over=normalised, pinned=2, inpainting=join)
    for i, observation in enumerate(observations):
        saved.update({f"{i}/{key}": value for key, value in observation.items()})
    np.savez(path, task_id=task_id, noise=noise, leftover=leftover, **saved)
