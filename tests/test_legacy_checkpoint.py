"""A checkpoint saved by an earlier release (commit c8c6528, before the package was laid out by idea) still
loads with its processors and samples the same chunks from the same observation and noise."""

from pathlib import Path

import torch
from lerobot.policies.factory import make_pre_post_processors
from safetensors.torch import load_file

from lerobot_ctvam.modeling_ctvam import CTVAMPolicy

CHECKPOINT = Path(__file__).parent / "data" / "ctvam_c8c6528"
TASK = "push the block to the red target"


def test_a_checkpoint_of_commit_c8c6528_loads_and_samples_the_same_chunks():
    reference = load_file(CHECKPOINT / "reference.safetensors")
    policy = CTVAMPolicy.from_pretrained(CHECKPOINT)
    # That code started the flow at the noise itself; the small preset now starts at its mean (scale 0).
    policy.config.inference_noise_scale = 1.0
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(CHECKPOINT))
    observation = {k: v for k, v in reference.items() if k.startswith("observation.")}
    chunk = policy.predict_action_chunk(pre({**observation, "task": [TASK]}), noise=reference["noise"])
    torch.testing.assert_close(chunk, reference["chunk"], rtol=1e-5, atol=1e-5)
    policy.reset()
    joined = policy.predict_action_chunk(
        pre({**observation, "task": [TASK]}), noise=reference["noise"], inference_delay=2,
        prev_chunk_left_over=reference["leftover"], inpainting="fci", pinned=2,  # as that code pinned delay 2
    )  # fmt: skip
    torch.testing.assert_close(joined, reference["chunk_fci_delay2"], rtol=1e-5, atol=1e-5)
