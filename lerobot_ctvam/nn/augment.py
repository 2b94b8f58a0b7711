"""Training-time image augmentation: DrQ's random shift (pad and crop) for pixel-based control."""

import torch
import torch.nn.functional as F
from torch import Tensor


def random_shift(images: Tensor, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """Shift each sample's images by the same random integer offset in [-pad, pad] on both axes.

    images (B, ..., C, H, W): every frame and channel of one sample moves together (the history of a
    camera stays aligned); edges are replicated, so no black borders appear (Kostrikov et al., DrQ).
    """
    if pad <= 0:
        return images
    b, *rest, h, w = images.shape
    flat = images.reshape(b, -1, h, w)
    padded = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
    offset_y, offset_x = torch.randint(0, 2 * pad + 1, (2, b, 1), device=images.device, generator=generator)
    rows = (offset_y + torch.arange(h, device=images.device))[:, None, :, None]  # (B, 1, H, 1)
    cols = (offset_x + torch.arange(w, device=images.device))[:, None, None, :]  # (B, 1, 1, W)
    batch = torch.arange(b, device=images.device)[:, None, None, None]
    channels = torch.arange(flat.shape[1], device=images.device)[None, :, None, None]
    return padded[batch, channels, rows, cols].reshape(images.shape)
