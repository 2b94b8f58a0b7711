"""`lerobot-train --policy.type=ctvam` on the dataset shapes users have: observation history, LIBERO's
keys and sizes, four cameras, a pretrained DINOv3 backbone (local path and Hub cache), then acting."""

import shutil

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_STATE
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from conftest import PRIMARY, WRIST, write_dataset
from lerobot_ctvam.nn.backbone import NO_ROPE_AUGMENTATION, architecture_of, dinov3_config_from
from lerobot_ctvam.configuration_ctvam import LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY, CTVAMConfig
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from test_train_cli import TINY_FLAGS, run

pytestmark = pytest.mark.slow  # lerobot-train runs


def train(dataset_root, out, *flags, env=None):
    return run(
        [
            "--policy.type=ctvam",
            *TINY_FLAGS,
            "--policy.push_to_hub=false",
            "--dataset.repo_id=local/setup",
            f"--dataset.root={dataset_root}",
            f"--output_dir={out}",
            "--steps=2",
            "--save_freq=2",
            "--log_freq=1",
            "--batch_size=2",
            "--num_workers=0",
            "--trackio.enable=false",
            *flags,
        ],
        cwd=out.parent,
        env=env,
    )


def load(out):
    path = out / "checkpoints" / "last" / "pretrained_model"
    policy = CTVAMPolicy.from_pretrained(path)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def act(policy, pre, post, dataset, cameras, indices=(0, 7)):
    items = [dataset[i] for i in indices]
    batch = {k: torch.stack([it[k] for it in items]) for k in (*cameras, OBS_STATE)}
    batch["task"] = [it["task"] for it in items]
    policy.reset()
    return torch.stack([post(policy.select_action(pre(dict(batch)))) for _ in range(3)], dim=1)


def test_observation_history_trains_and_acts(tiny_dataset, tmp_path):
    out = tmp_path / "train"
    train(tiny_dataset, out, "--policy.n_obs_steps=2")
    policy, pre, post = load(out)
    assert policy.config.n_obs_steps == 2
    actions = act(policy, pre, post, LeRobotDataset("local/tiny", root=tiny_dataset), (PRIMARY, WRIST))
    assert actions.shape == (2, 3, 4) and torch.isfinite(actions).all()


def test_libero_shaped_dataset(tmp_path):
    """LIBERO's keys and sizes: agentview and wrist at 256 px, 8-D state, 7-D action, task strings."""
    cameras = (LIBERO_PRIMARY_KEY, LIBERO_WRIST_KEY)
    tasks = ["put the bowl on the plate", "open the top drawer"]
    root = tmp_path / "libero"
    dataset = write_dataset(root, episodes=2, frames=8, image=256, cameras=cameras, state_dim=8, action_dim=7, tasks=tasks)
    out = tmp_path / "train"
    train(root, out)
    policy, pre, post = load(out)
    assert (policy.primary_key, policy.wrist_key) == cameras and policy.config.tasks == tasks
    actions = act(policy, pre, post, dataset, cameras)
    assert actions.shape == (2, 3, 7) and torch.isfinite(actions).all()


def test_four_cameras_train_with_the_two_named(tmp_path):
    cameras = ("observation.images.top", "observation.images.left_wrist", "observation.images.right_wrist", "observation.images.low")
    root = tmp_path / "aloha"
    dataset = write_dataset(root, episodes=2, frames=8, image=32, cameras=cameras, state_dim=14, action_dim=14)
    out = tmp_path / "train"
    log = train(root, out, f"--policy.primary_image_key={cameras[0]}", f"--policy.wrist_image_key={cameras[2]}")
    assert "ignores ['observation.images.left_wrist', 'observation.images.low']" in log
    policy, pre, post = load(out)
    assert (policy.primary_key, policy.wrist_key) == (cameras[0], cameras[2])
    actions = act(policy, pre, post, dataset, cameras)
    assert actions.shape == (2, 3, 14) and torch.isfinite(actions).all()


# Deliberately not transformers' defaults, so a rebuild from the size fields alone would differ.
UNUSUAL_DINOV3 = dict(
    hidden_size=32,
    num_hidden_layers=3,
    num_attention_heads=2,
    intermediate_size=48,
    hidden_act="silu",
    use_gated_mlp=True,
    layer_norm_eps=1e-6,
    rope_theta=37.0,
    layerscale_value=0.3,
    key_bias=True,
    mlp_bias=False,
    num_register_tokens=2,
    patch_size=8,
    image_size=32,
    pos_embed_rescale=2.0,  # the hub configs' RoPE jitter, which CT-VAM turns off
)


@pytest.fixture(scope="module")
def hub_dinov3(tmp_path_factory):
    """A random DINOv3 with unusual settings, saved as a local folder and in the Hub cache layout."""
    root = tmp_path_factory.mktemp("dinov3")
    torch.manual_seed(5)
    model = DINOv3ViTModel(DINOv3ViTConfig(**UNUSUAL_DINOV3)).eval()
    model.save_pretrained(root / "local")
    repo = root / "hub" / "models--me--dinov3-unusual"
    model.save_pretrained(repo / "snapshots" / ("b" * 40))
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("b" * 40)
    return model, root


@pytest.mark.parametrize("source", ["local", "hub"])
def test_pretrained_backbone_round_trip(tiny_dataset, tmp_path, hub_dinov3, source):
    reference, root = hub_dinov3
    name = str(root / "local") if source == "local" else "me/dinov3-unusual"
    out = tmp_path / "train"
    # The tiny preset's depth is 2: visual layer 3 exists only in the loaded backbone.
    train(tiny_dataset, out, f"--policy.vision_backbone={name}", "--policy.visual_layers=[1,3]",
          env={"HF_HUB_CACHE": str(root / "hub")})
    if source == "local":
        shutil.rmtree(root / "local")  # the checkpoint must not need it
    policy, *_ = load(out)
    vit = policy.model.backbone.vit
    assert policy.model.backbone.frozen
    assert architecture_of(vit.config) == {**architecture_of(reference.config), **NO_ROPE_AUGMENTATION}
    for (key, value), expected in zip(vit.state_dict().items(), reference.state_dict().values(), strict=True):
        assert torch.equal(value, expected), key  # frozen through training, rebuilt bit for bit
    images = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        got = vit(pixel_values=images, output_hidden_states=True).hidden_states
        want = reference(pixel_values=images, output_hidden_states=True).hidden_states
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b)


def test_random_paper_backbone_is_vit_s_plus():
    """The paper preset's random backbone has ViT-S+/16's transformers settings (SwiGLU with SiLU)."""
    vit = dinov3_config_from(CTVAMConfig(preset="paper"))
    assert (vit.hidden_size, vit.num_hidden_layers, vit.num_attention_heads, vit.intermediate_size) == (384, 12, 6, 1536)
    assert (vit.hidden_act, vit.use_gated_mlp, vit.num_register_tokens, vit.patch_size) == ("silu", True, 4, 16)
    assert (vit.layer_norm_eps, vit.rope_theta, vit.key_bias) == (1e-5, 100.0, False)
