"""What a CT-VAM checkpoint was built for (task vocabulary in id order, feature shapes), so that
processors of another checkpoint, or a config.json edited after training, are refused by name instead
of permuting task ids or rescaling actions in silence.

The preprocessor stores the fingerprint in its JSON and hands it to the policy with every batch
(OBS_FINGERPRINT); the policy's weights carry a digest of it (a buffer in model.safetensors).
Dataset statistics are not part of it: fine-tuning on new data legitimately swaps them.
"""

import hashlib
import json

from lerobot_ctvam.configuration_ctvam import CTVAMConfig

OBS_FINGERPRINT = "observation.ctvam_fingerprint"


def fingerprint_of(config: CTVAMConfig) -> dict:
    """Tasks and the shapes of every feature the checkpoint was trained with: its inputs and outputs, and
    the training-only aux target and ignored features (input features in checkpoints saved before they were
    split off, so those keep their fingerprint)."""
    features = {**config.input_features, **config.output_features, **config.ignored_features}
    if config.aux_target_key and config.aux_target_feature is not None:
        features[config.aux_target_key] = config.aux_target_feature
    return {"tasks": list(config.tasks), "features": {key: list(features[key].shape) for key in sorted(features)}}


def digest_of(fingerprint: dict) -> bytes:
    return hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).digest()[:16]


def check_fingerprint(expected: dict, found: dict, source: str) -> None:
    """Raise a ValueError naming what differs between the policy's fingerprint and ``source``'s."""
    problems = []
    if found["tasks"] != expected["tasks"]:
        problems.append(f"task vocabulary {found['tasks']} (the policy's, in id order: {expected['tasks']})")
    if found["features"] != expected["features"]:
        differ = sorted(
            key
            for key in set(found["features"]) | set(expected["features"])
            if found["features"].get(key) != expected["features"].get(key)
        )
        shapes = ", ".join(
            f"{key}: {found['features'].get(key)} vs {expected['features'].get(key)}" for key in differ
        )
        problems.append(f"feature shapes ({shapes}; {source}'s vs the policy's)")
    if problems:
        raise ValueError(
            f"{source} does not belong to this CT-VAM policy: it was built for {'; '.join(problems)}. "
            "Load the processors saved with the checkpoint (make_pre_post_processors(config, pretrained_path=<the "
            "checkpoint>))."
        )
