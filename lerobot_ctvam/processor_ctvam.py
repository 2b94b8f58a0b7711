"""Pre/post-processors of CT-VAM: task string -> id, camera frames checked and resized, normalise
(ImageNet for cameras, [-1, 1] actions)."""

import json
from copy import deepcopy
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
import torchvision.transforms.v2.functional as TF
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
    load_pretrained_policy_processors,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import (
    IMAGENET_STATS,
    OBS_STATE,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)

from safetensors import SafetensorError, safe_open

from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.fingerprint import OBS_FINGERPRINT, fingerprint_of

OBS_TASK_ID = "observation.task_id"
# lerobot-policy-server warms a deployment up with this task on one all-zero observation before it serves,
# and discards the chunk (lerobot/remote_inference/deployment.py).
LEROBOT_WARMUP_TASK = "warmup"


@ProcessorStepRegistry.register(name="ctvam_task_id")
@dataclass
class TaskIdProcessorStep(ObservationProcessorStep):
    """Maps the transition's `task` string(s) to ids of the saved task vocabulary (the one-hot condition),
    and hands the policy the fingerprint of the checkpoint these processors were built for."""

    tasks: list[str] = field(default_factory=list)
    task_key: str = "task"
    fingerprint: dict | None = None  # None in processors saved before fingerprints existed

    def __post_init__(self):
        # The ids come from `tasks`, the policy checks `fingerprint`: a policy_preprocessor.json whose task
        # list was edited (reordered) alone would map tasks to other ids behind a matching fingerprint.
        if self.fingerprint is not None and list(self.fingerprint["tasks"]) != list(self.tasks):
            raise ValueError(
                f"The ctvam_task_id step maps the tasks {list(self.tasks)} (in id order) but was built for a "
                f"checkpoint whose tasks are {list(self.fingerprint['tasks'])}: was policy_preprocessor.json "
                "edited? Use the processors saved with the checkpoint."
            )

    def observation(self, observation: dict) -> dict:
        complementary = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = complementary.get(self.task_key)
        if task is None:
            raise ValueError(
                f"CT-VAM is task-conditioned but the batch has no '{self.task_key}' string. "
                f"Known tasks: {self.tasks}."
            )
        names = [task] if isinstance(task, str) else list(task)
        state = observation.get(OBS_STATE)
        self._check_state(state)
        batch_size = None if state is None or state.dim() < 2 else state.shape[0]
        if batch_size == 0:
            raise ValueError(f"The batch is empty: '{OBS_STATE}' has shape {tuple(state.shape)}.")
        if not names or (batch_size is not None and len(names) != batch_size):
            raise ValueError(
                f"The batch has {batch_size} observations but {len(names)} task string(s) {names[:4]}: "
                "give one task per observation."
            )
        vocab = {name: i for i, name in enumerate(self.tasks)}
        warmup = set(names) == {LEROBOT_WARMUP_TASK} and LEROBOT_WARMUP_TASK not in vocab
        if warmup and not any(torch.is_tensor(v) and v.any() for v in observation.values()):
            names = [self.tasks[0]] * len(names)  # the server's warm-up: any known task will do
        unknown = sorted({n for n in names if n not in vocab})
        if unknown:
            raise ValueError(f"Unknown task(s) {unknown}. This CT-VAM checkpoint knows: {self.tasks}.")
        observation = dict(observation)
        observation[OBS_TASK_ID] = torch.tensor([vocab[n] for n in names], dtype=torch.long)
        if self.fingerprint is not None:  # with the task list the ids above came from
            observation[OBS_FINGERPRINT] = {**self.fingerprint, "tasks": list(self.tasks)}
        return observation

    def _check_state(self, state) -> None:
        """The state as the normaliser takes it: a tensor with the checkpoint's number of values per frame."""
        if state is None:
            return
        if not isinstance(state, torch.Tensor):
            raise TypeError(
                f"'{OBS_STATE}' is a {type(state).__module__}.{type(state).__name__}; CT-VAM's preprocessor "
                "takes torch tensors (torch.from_numpy(state) for a numpy array)."
            )
        trained = (self.fingerprint or {}).get("features", {}).get(OBS_STATE)
        if trained is not None and (state.dim() == 0 or list(state.shape[-1:]) != list(trained)):
            raise ValueError(
                f"'{OBS_STATE}' has shape {tuple(state.shape)}: {state.shape[-1] if state.dim() else 0} values "
                f"per frame, but this CT-VAM checkpoint was trained on {trained[0]}. Check the robot's state "
                "keys and their order against the training dataset's."
            )

    def get_config(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "task_key": self.task_key, "fingerprint": self.fingerprint}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="ctvam_camera_frames")
@dataclass
class CameraFramesProcessorStep(ObservationProcessorStep):
    """Camera frames as the backbone takes them: float in [0, 1], (..., 3, S, S), any leading axes
    (batch, observation history). uint8 frames (what cameras give) are scaled by 1/255; anything
    that is not an RGB image in [0, 1] is refused with the key, layout, dtype and range. Keys that
    are not cameras (e.g. the dataset's `<camera>_is_pad` flags) pass through; a float64 state is
    cast to float32."""

    camera_keys: list[str] = field(default_factory=list)
    size: int = 224

    def observation(self, observation: dict) -> dict:
        observation = dict(observation)
        for key in self.camera_keys:
            if key in observation:
                observation[key] = self._frames(key, observation[key])
        state = observation.get(OBS_STATE)
        if isinstance(state, torch.Tensor) and state.dtype == torch.float64:
            observation[OBS_STATE] = state.float()
        return observation

    def _frames(self, key: str, frames: torch.Tensor) -> torch.Tensor:
        if frames.dim() < 3 or frames.shape[-3] != 3:
            layout = " (channels last: permute to channels first)" if frames.shape[-1:] == (3,) else ""
            raise ValueError(
                f"Camera '{key}' has shape {tuple(frames.shape)}{layout}; CT-VAM takes RGB frames as (..., 3, H, W)."
            )
        if frames.dtype == torch.uint8:
            frames = frames.float() / 255.0
        elif not frames.is_floating_point():
            raise ValueError(f"Camera '{key}' has dtype {frames.dtype}; CT-VAM takes uint8 or float frames in [0, 1].")
        else:
            low, high = (value.item() for value in torch.aminmax(frames))
            if low < -1e-3 or high > 1 + 1e-3:
                raise ValueError(
                    f"Camera '{key}' ({frames.dtype}) has values in [{low:.3g}, {high:.3g}]; CT-VAM takes float "
                    "frames in [0, 1] (divide 0-255 frames by 255, or pass them as uint8)."
                )
            frames = frames.float()
        if tuple(frames.shape[-2:]) != (self.size, self.size):
            leading = frames.shape[:-3]
            frames = TF.resize(frames.reshape(-1, *frames.shape[-3:]), [self.size, self.size], antialias=True)
            frames = frames.clamp(0.0, 1.0).reshape(*leading, 3, self.size, self.size)
        return frames

    def get_config(self) -> dict[str, Any]:
        return {"camera_keys": list(self.camera_keys), "size": self.size}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def with_imagenet_camera_stats(config: CTVAMConfig, dataset_stats: dict | None) -> dict:
    """The backbone expects ImageNet-normalised pixels whatever the dataset's own image statistics are
    (and with no dataset statistics at all)."""
    stats = deepcopy(dataset_stats) if dataset_stats is not None else {}
    for key in config.image_features:
        stats[key] = {**stats.get(key, {}), **{k: torch.tensor(v) for k, v in IMAGENET_STATS.items()}}
    return stats


def make_ctvam_pre_post_processors(
    config: CTVAMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """rename -> batch -> task id -> device -> camera frames -> normalise;  unnormalise -> cpu.

    The normaliser also takes the aux target (in training batches only) to the space of the perception
    head's loss."""
    config.take_tasks_from(dataset_meta)
    steps = make_default_policy_processor_steps(
        config, with_imagenet_camera_stats(config, dataset_stats), normalizer_device=config.device
    )
    normalize = steps.normalize
    if config.aux_target_key and config.aux_target_feature is not None:  # a training target, not an input
        normalize = replace(normalize, features={**normalize.features, config.aux_target_key: config.aux_target_feature})
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        TaskIdProcessorStep(tasks=list(config.tasks), fingerprint=fingerprint_of(config)),
        steps.to_device,
        CameraFramesProcessorStep(camera_keys=sorted(set(config.camera_keys)), size=config.image_size),
        normalize,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])


def check_saved_processors(folder: Path) -> None:
    """The processors' JSON files and their state files (the normaliser's statistics) are readable: a
    truncated or corrupt file is named here, not when LeRobot deserialises it without its name."""
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        path = folder / name
        if not path.is_file():
            continue
        try:
            steps = json.loads(path.read_text()).get("steps", [])
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as error:
            raise ValueError(f"The CT-VAM processor file {path} is not valid JSON: {error}") from error
        for step in steps:
            state_file = step.get("state_file") if isinstance(step, dict) else None
            if state_file is None or not (folder / state_file).is_file():
                continue
            try:
                with safe_open(folder / state_file, framework="pt") as state:
                    for key in state.keys():  # noqa: SIM118  (reads every tensor: a truncated body fails too)
                        state.get_tensor(key)
            except (OSError, SafetensorError) as error:
                raise ValueError(
                    f"Cannot read {folder / state_file} (the {step.get('registry_name')} statistics of {name}): "
                    f"{error}. The file is truncated or corrupt: copy it again from the checkpoint."
                ) from error


def make_ctvam_pre_post_processors_from_pretrained(
    config: CTVAMConfig,
    pretrained_path: str,
    *,
    revision: str | None = None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    preprocessor_config_filename: str = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json",
    postprocessor_config_filename: str = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json",
    **_: Any,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """A checkpoint's saved processors (LeRobot's factory calls this by name). lerobot-train, resuming or
    fine-tuning, sets the normaliser's features to the policy's inputs and outputs: the aux target, a
    training target and no input, is added back so that its loss sees it normalised as in the first run."""
    if Path(str(pretrained_path)).is_dir():
        check_saved_processors(Path(str(pretrained_path)))
    overrides = dict(preprocessor_overrides or {})
    normalizer = overrides.get("normalizer_processor")
    if config.aux_target_key and config.aux_target_feature is not None and normalizer and "features" in normalizer:
        features = {**normalizer["features"], config.aux_target_key: config.aux_target_feature}
        overrides["normalizer_processor"] = {**normalizer, "features": features}
    return load_pretrained_policy_processors(
        pretrained_path,
        revision=revision,
        preprocessor_overrides=overrides,
        postprocessor_overrides=postprocessor_overrides,
        preprocessor_config_filename=preprocessor_config_filename,
        postprocessor_config_filename=postprocessor_config_filename,
        trust_remote_code=config.trust_remote_code,
    )
