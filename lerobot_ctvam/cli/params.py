"""`ctvam-params`: parameter count of a CT-VAM preset, per component (e.g. `ctvam-params --preset=paper`)."""

import argparse

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_ctvam.configuration_ctvam import LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY, CTVAMConfig
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy


def libero_shaped_config(preset: str, **overrides) -> CTVAMConfig:
    """A CT-VAM config with LIBERO's features (two cameras, 8-D state, 7-D action) and 10 tasks."""
    size = 224 if preset == "paper" else 96
    return CTVAMConfig(
        preset=preset,
        device="cpu",
        tasks=[f"task {i}" for i in range(10)],
        input_features={
            LIBERO_PRIMARY_KEY: PolicyFeature(FeatureType.VISUAL, (3, size, size)),
            LIBERO_WRIST_KEY: PolicyFeature(FeatureType.VISUAL, (3, size, size)),
            OBS_STATE: PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))},
        **overrides,
    )


def count_parameters(policy: CTVAMPolicy) -> dict[str, int]:
    model = policy.model
    parts = {
        "backbone (DINOv3 ViT)": model.backbone,
        "visual projection W_vis": model.visual_proj,
        "wrist-query fusion": model.fusion,
        "TARS decoder layers": model.layers,
    }
    counts = {name: sum(p.numel() for p in module.parameters()) for name, module in parts.items()}
    counts["other (embeddings, queries, head)"] = sum(p.numel() for p in model.parameters()) - sum(counts.values())
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", choices=["paper", "small"], default="paper")
    args = parser.parse_args()
    counts = count_parameters(CTVAMPolicy(libero_shaped_config(args.preset)))
    print(f"CT-VAM '{args.preset}' preset (LIBERO-shaped inputs: 2 cameras, 8-D state, 7-D action, 10 tasks)")
    for name, n in counts.items():
        print(f"  {name:<36} {n / 1e6:8.2f}M")


if __name__ == "__main__":
    main()
