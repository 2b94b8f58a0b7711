"""Pre/post-processors of CT-VAM: task string -> id, resize, normalise (ImageNet for cameras, [-1, 1] actions)."""

from copy import deepcopy
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ImageCropResizeProcessorStep,
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import IMAGENET_STATS

from lerobot_ctvam.configuration_ctvam import CTVAMConfig

OBS_TASK_ID = "observation.task_id"


@ProcessorStepRegistry.register(name="ctvam_task_id")
@dataclass
class TaskIdProcessorStep(ObservationProcessorStep):
    """Maps the transition's `task` string(s) to ids of the saved task vocabulary (the one-hot condition)."""

    tasks: list[str] = field(default_factory=list)
    task_key: str = "task"

    def observation(self, observation: dict) -> dict:
        complementary = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = complementary.get(self.task_key)
        if task is None:
            raise ValueError(
                f"CT-VAM is task-conditioned but the batch has no '{self.task_key}' string. "
                f"Known tasks: {self.tasks}."
            )
        names = [task] if isinstance(task, str) else list(task)
        vocab = {name: i for i, name in enumerate(self.tasks)}
        unknown = sorted({n for n in names if n not in vocab})
        if unknown:
            raise ValueError(f"Unknown task(s) {unknown}. This CT-VAM checkpoint knows: {self.tasks}.")
        observation = dict(observation)
        observation[OBS_TASK_ID] = torch.tensor([vocab[n] for n in names], dtype=torch.long)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "task_key": self.task_key}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def with_imagenet_camera_stats(config: CTVAMConfig, dataset_stats: dict | None) -> dict | None:
    """The backbone expects ImageNet-normalised pixels whatever the dataset's own image statistics are."""
    if dataset_stats is None:
        return None
    stats = deepcopy(dataset_stats)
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
    """rename -> batch -> task id -> device -> resize -> normalise;  unnormalise -> cpu."""
    config.take_tasks_from(dataset_meta)
    steps = make_default_policy_processor_steps(
        config, with_imagenet_camera_stats(config, dataset_stats), normalizer_device=config.device
    )
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        TaskIdProcessorStep(tasks=list(config.tasks)),
        steps.to_device,
        ImageCropResizeProcessorStep(resize_size=(config.image_size, config.image_size)),
        steps.normalize,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])
