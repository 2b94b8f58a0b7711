"""DINOv3 ViT backbone with layer taps: hidden states of chosen layers become visual memories."""

import logging

import torch
from torch import Tensor, nn
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from lerobot_ctvam.configuration_ctvam import CTVAMConfig

logger = logging.getLogger(__name__)


# DINOv3's self-supervised recipe shifts, jitters and rescales the RoPE coordinates at random in
# training; a policy that must locate things from one fixed camera learns faster without that, so every
# CT-VAM backbone (random or pretrained, frozen or not) has them off, in training and after reloading.
NO_ROPE_AUGMENTATION = dict(pos_embed_shift=None, pos_embed_jitter=None, pos_embed_rescale=None)


def dinov3_config_from(config: CTVAMConfig) -> DINOv3ViTConfig:
    """The backbone's transformers config: the one a pretrained backbone came with (saved in the
    checkpoint as ``backbone_config``), else the preset's architecture."""
    if config.backbone_config is not None:
        return DINOv3ViTConfig(**{**config.backbone_config, **NO_ROPE_AUGMENTATION})
    return DINOv3ViTConfig(
        hidden_size=config.backbone_hidden_size,
        num_hidden_layers=config.backbone_num_layers,
        num_attention_heads=config.backbone_num_heads,
        intermediate_size=config.backbone_intermediate_size,
        use_gated_mlp=config.backbone_gated_mlp,
        hidden_act=config.backbone_hidden_act,
        patch_size=config.backbone_patch_size,
        num_register_tokens=config.backbone_num_registers,
        image_size=config.image_size,
        **NO_ROPE_AUGMENTATION,
    )


def architecture_of(vit_config: DINOv3ViTConfig) -> dict:
    """Every architecture field of a transformers DINOv3 config (its own dataclass fields), JSON-ready."""
    fields = [name for name in DINOv3ViTConfig.__annotations__ if not name.startswith("_")]
    return {name: getattr(vit_config, name) for name in fields}


def load_pretrained_dinov3(name_or_path: str) -> DINOv3ViTModel:
    """A transformers DINOv3 from a hub id or local path, with the RoPE augmentation off."""
    return DINOv3ViTModel.from_pretrained(name_or_path, **NO_ROPE_AUGMENTATION)  # kwargs update its config


def prime_factors(n: int) -> list[int]:
    factors, p = [], 2
    while n > 1:
        while n % p == 0:
            factors.append(p)
            n //= p
        p += 1
    return factors


class ConvStem(nn.Module):
    """Early convolutions in place of the ViT's one-layer patchify (Xiao et al. 2021, "Early convolutions
    help transformers see better"): 3x3 convolutions whose strides multiply to the patch size, then a 1x1
    projection, so the token grid is unchanged. Small objects (a 5 cm block is ~6 px of a 96 px view)
    get local edge detectors and a receptive field that overlaps the neighbouring patches.
    """

    def __init__(self, hidden_size: int, patch_size: int):
        super().__init__()
        layers, channels = [], 3
        strides = prime_factors(patch_size)
        for i, stride in enumerate(strides):
            out = max(16, hidden_size >> (len(strides) - 1 - i))
            kernel = 3 if stride <= 3 else stride
            layers += [
                nn.Conv2d(channels, out, kernel, stride, padding=(kernel - stride + 1) // 2, bias=False),
                nn.GroupNorm(8 if out % 8 == 0 else 1, out),
                nn.GELU(),
            ]
            channels = out
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Conv2d(channels, hidden_size, 1)

    @property
    def weight(self) -> Tensor:
        return self.proj.weight  # transformers' DINOv3 embeddings read the input dtype from the patchify's weight

    def forward(self, pixel_values: Tensor) -> Tensor:
        return self.proj(self.convs(pixel_values))  # (N, 3, S, S) -> (N, d_b, S / patch, S / patch)


def record_backbone_architecture(config: CTVAMConfig, vit_config: DINOv3ViTConfig) -> None:
    """Write a loaded backbone's whole transformers config into the CT-VAM config, so the checkpoint
    rebuilds exactly that architecture offline; the size fields follow it."""
    config.backbone_config = architecture_of(vit_config)
    config.backbone_hidden_size = vit_config.hidden_size
    config.backbone_num_layers = vit_config.num_hidden_layers
    config.backbone_num_heads = vit_config.num_attention_heads
    config.backbone_intermediate_size = vit_config.intermediate_size
    config.backbone_gated_mlp = vit_config.use_gated_mlp
    config.backbone_hidden_act = vit_config.hidden_act
    config.backbone_patch_size = vit_config.patch_size
    config.backbone_num_registers = vit_config.num_register_tokens


class DINOv3Taps(nn.Module):
    """Runs a transformers DINOv3 ViT and returns the [cls; registers; patches] tokens of tapped layers."""

    def __init__(self, config: CTVAMConfig, load_pretrained: bool):
        super().__init__()
        if load_pretrained and config.vision_backbone is not None:
            self.vit = load_pretrained_dinov3(config.vision_backbone)
            record_backbone_architecture(config, self.vit.config)
        else:
            self.vit = DINOv3ViTModel(dinov3_config_from(config))
        if config.backbone_conv_stem:
            self.vit.embeddings.patch_embeddings = ConvStem(config.backbone_hidden_size, config.backbone_patch_size)
        depth = self.vit.config.num_hidden_layers
        if max(config.visual_layers) > depth:
            raise ValueError(
                f"visual_layers {config.visual_layers} exceed the depth of the backbone "
                f"({config.vision_backbone or 'random'}: {depth} layers)."
            )
        self.layers = list(config.visual_layers)
        self.frozen = config.backbone_frozen
        # Parts that never reach a tapped layer get no gradient: keep them out of the optimizer (and DDP).
        unused = [self.vit.norm, *self.vit.model.layer[max(self.layers) :]]
        for module in unused:
            module.requires_grad_(False)
        self.vit.embeddings.mask_token.requires_grad_(False)
        if self.frozen:
            self.vit.requires_grad_(False)
            self.vit.eval()
        elif config.vision_backbone is None:
            logger.info("CT-VAM: DINOv3 backbone built with random weights; it is trained with the policy.")

    @property
    def hidden_size(self) -> int:
        return self.vit.config.hidden_size

    @property
    def global_tokens(self) -> Tensor:
        """(N0, d_b) register tokens (the class token when the ViT has no registers): query prototypes."""
        emb = self.vit.embeddings
        return emb.register_tokens[0] if self.vit.config.num_register_tokens > 0 else emb.cls_token[0]

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.vit.eval()  # a frozen backbone never switches to training behaviour (drop-path, jitter)
        return self

    def forward(self, images: Tensor) -> Tensor:
        """images (N, 3, S, S), normalised -> (N, L, 1 + R + P, d_b) tokens of the tapped layers."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            hidden = self.vit(pixel_values=images, output_hidden_states=True).hidden_states
        # hidden[0] is the embedding output, hidden[i] the output of layer i.
        return torch.stack([hidden[i] for i in self.layers], dim=1)
