"""The CT-VAM network: query initialisation, cached sampling, gradients, presets."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from conftest import TINY, tiny_batch, tiny_config
from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.sampling.flow import euler_sample
from lerobot_ctvam.nn.fusion import WristQueryFusion
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.nn.model import plan_target
from lerobot_ctvam.cli.params import count_parameters, libero_shaped_config


def test_action_queries_start_as_projected_registers():
    torch.manual_seed(0)
    model = CTVAMPolicy(tiny_config(action_query_noise_std=0.0, num_action_queries=10)).model
    registers = model.backbone.vit.embeddings.register_tokens[0]  # (4, d_b)
    projected = model.visual_proj(registers)
    assert model.action_queries.shape == (10, 32)
    torch.testing.assert_close(model.action_queries.data, projected[torch.arange(10) % 4])


def test_action_query_noise_has_the_configured_scale():
    torch.manual_seed(0)
    model = CTVAMPolicy(tiny_config(action_query_noise_std=0.05, num_action_queries=64)).model
    projected = model.visual_proj(model.backbone.vit.embeddings.register_tokens[0])
    residual = model.action_queries.data - projected[torch.arange(64) % 4]
    assert abs(residual.std().item() - 0.05) < 0.01


def test_visual_memory_tells_patches_apart_by_position():
    """In a uniform image every ViT token is the same; the memory must still know where each patch is."""
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config()).eval()
    batch = tiny_batch(policy.config, batch_size=1)
    for key in policy.config.image_features:
        batch[key] = torch.zeros_like(batch[key])
    with torch.no_grad():
        memory = policy.model.encode(policy._observation(policy._remember(batch)))
    n_patches = (policy.config.image_size // policy.config.backbone_patch_size) ** 2
    keys = memory[0]["dense"][0][0].transpose(0, 1).flatten(1)[:n_patches]  # (P, heads * head_dim)
    assert torch.cdist(keys, keys).add(torch.eye(n_patches) * 1e3).min() > 1e-3


def test_cached_and_uncached_sampling_agree():
    """Reusing the memory K/V over all Euler steps gives the chunk a full recomputation gives."""
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config(n_obs_steps=2)).eval()
    batch = tiny_batch(policy.config, batch_size=2)
    obs = policy._observation(batch)
    noise = torch.rand(2, 8, 4) * 2 - 1
    with torch.no_grad():
        cached = policy.model.sample(obs, noise=noise)
        uncached = euler_sample(
            lambda a, tau: policy.model.velocity(a, tau, policy.model.encode(obs)), noise, policy.config.num_inference_steps
        )
    torch.testing.assert_close(cached, uncached)


@pytest.mark.parametrize(
    "switches",
    [
        {"attention": "tars"},
        {"attention": "shared_softmax"},
        {"attention": "plain"},
        {"backbone_conv_stem": True},
        {"num_keypoints": 4, "n_obs_steps": 2},
    ],
)
def test_gradients_reach_every_trainable_part(switches):
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config(**switches))
    loss, _ = policy(tiny_batch(policy.config))
    loss.backward()
    no_grad = [n for n, p in policy.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert no_grad == []
    assert any(n.startswith("model.backbone.") for n, p in policy.named_parameters() if p.requires_grad)


def test_fixed_queries_are_not_trained():
    policy = CTVAMPolicy(tiny_config(learnable_action_queries=False))
    assert not policy.model.action_queries.requires_grad
    loss, _ = policy(tiny_batch(policy.config))
    loss.backward()
    assert policy.model.action_queries.grad is None


@pytest.fixture(scope="module")
def pretrained_backbone_dir(tmp_path_factory):
    """A DINOv3 checkpoint on disk, standing in for a hub id (loaded with the same from_pretrained)."""
    path = tmp_path_factory.mktemp("dinov3")
    torch.manual_seed(123)
    config = DINOv3ViTConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=48,
                             hidden_act="silu", use_gated_mlp=True, num_register_tokens=4, patch_size=8)
    DINOv3ViTModel(config).save_pretrained(path)  # transformers' own config, not one built by CT-VAM
    return path


def test_pretrained_backbone_is_loaded_frozen_and_gets_no_gradient(pretrained_backbone_dir):
    policy = CTVAMPolicy(tiny_config(vision_backbone=str(pretrained_backbone_dir)))
    reference = DINOv3ViTModel.from_pretrained(pretrained_backbone_dir)
    for (name, p), ref in zip(policy.model.backbone.vit.named_parameters(), reference.parameters(), strict=True):
        assert torch.equal(p, ref), name
        assert not p.requires_grad
    policy.train()
    assert not policy.model.backbone.vit.training
    loss, _ = policy(tiny_batch(policy.config))
    loss.backward()
    assert all(p.grad is None for p in policy.model.backbone.parameters())
    assert policy.model.visual_proj.weight.grad is not None
    groups = policy.get_optim_params()
    assert len(groups) == 1 and not any(p is q for p in groups[0]["params"] for q in policy.model.backbone.parameters())


def test_freezing_a_random_backbone_is_refused():
    with pytest.raises(ValueError, match="randomly initialised backbone"):
        tiny_config(freeze_backbone=True)


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_training_reduces_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config())
    batch = tiny_batch(policy.config, batch_size=4)
    optim = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        torch.manual_seed(len(losses) % 4)  # the same four (noise, tau) draws, so the loss can fall
        loss, _ = policy(batch)
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(loss.item())
    assert sum(losses[-4:]) < 0.6 * sum(losses[:4])


@pytest.mark.parametrize("masked", [False, True])
def test_copy_padded_actions_count_in_the_loss_unless_masked(masked):
    """By default the padding past an episode's end is supervised (async runs those chunk positions)."""
    policy = CTVAMPolicy(tiny_config(do_mask_loss_for_padding=masked))
    batch = tiny_batch(policy.config, batch_size=2)
    padded = {**batch, "action_is_pad": batch["action_is_pad"].clone()}
    padded["action_is_pad"][:, 5:] = True
    losses = []
    for b in (batch, padded):
        torch.manual_seed(0)  # the same noise and flow times for both
        losses.append(policy(b)[0].item())
    assert (losses[0] != losses[1]) == masked


def test_paper_preset_has_68m_parameters():
    counts = count_parameters(CTVAMPolicy(libero_shaped_config("paper")))
    assert abs(counts["total"] - 68e6) <= 0.05 * 68e6
    assert abs(counts["backbone (DINOv3 ViT)"] - 28.7e6) < 0.1e6  # DINOv3 ViT-S+/16


def test_conv_stem_keeps_the_token_grid_of_the_patchify():
    images = torch.randn(2, 3, 32, 32)
    patchify, stem = (CTVAMPolicy(tiny_config(backbone_conv_stem=on)).model.backbone for on in (False, True))
    assert isinstance(patchify.vit.embeddings.patch_embeddings, torch.nn.Conv2d)
    assert not isinstance(stem.vit.embeddings.patch_embeddings, torch.nn.Conv2d)
    assert stem(images).shape == patchify(images).shape  # (N, L, 1 + R + (32 / 8)^2, d_b)


def test_conv_stem_with_pretrained_weights_is_refused():
    with pytest.raises(ValueError, match="backbone_conv_stem"):
        tiny_config(backbone_conv_stem=True, vision_backbone="facebook/dinov3-vits16plus-pretrain-lvd1689m")


def test_small_preset_trains_with_the_conv_stem_unless_its_backbone_is_pretrained():
    # The main job's recipe is the preset's; a pretrained backbone keeps its patch embedding (no error
    # for a flag the user did not set).
    assert (tiny_config().backbone_conv_stem, tiny_config().image_random_shift) == (True, 0)
    assert not tiny_config(vision_backbone="facebook/dinov3-vits16plus-pretrain-lvd1689m").backbone_conv_stem


def test_learning_rates_come_from_the_preset_unless_given():
    # The small preset trains from scratch at 1e-3 (the main job's recipe); the paper preset keeps 1e-4.
    small, paper = CTVAMConfig(preset="small"), CTVAMConfig(preset="paper")
    assert (small.optimizer_lr, small.optimizer_lr_backbone) == (1e-3, 1e-3)
    assert (paper.optimizer_lr, paper.optimizer_lr_backbone) == (1e-4, 1e-4)
    assert small.get_optimizer_preset().lr == 1e-3
    given = CTVAMPolicy(tiny_config(optimizer_lr=3e-4, optimizer_lr_backbone=2e-4))
    assert given.config.get_optimizer_preset().lr == 3e-4
    assert [group.get("lr") for group in given.get_optim_params()] == [None, 2e-4]  # None: the optimizer's lr
    with pytest.raises(ValueError, match="optimizer_lr must be positive"):
        CTVAMConfig(preset="small", optimizer_lr=0.0)


def test_keypoints_join_the_dense_stream_as_tokens_per_view_frame_and_layer():
    torch.manual_seed(0)
    plain = CTVAMPolicy(tiny_config(n_obs_steps=2)).model
    with_kp = CTVAMPolicy(tiny_config(n_obs_steps=2, num_keypoints=5)).model
    batch = tiny_batch(with_kp.config, batch_size=2)
    obs = CTVAMPolicy(with_kp.config)._observation(batch)
    (k_plain, _), (k_kp, _) = plain.encode(obs)[0]["dense"], with_kp.encode(obs)[0]["dense"]
    assert k_kp.shape[-2] - k_plain.shape[-2] == 2 * 2 * 5  # 2 views x 2 frames x 5 keypoints


def aux_config(**overrides):
    config = tiny_config(aux_target_key=OBS_ENV_STATE, **overrides)
    config.input_features[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (6,))
    return config


@pytest.mark.slow  # seconds: kept out of the fast loop
def test_perception_head_learns_its_target_and_runs_without_it():
    torch.manual_seed(0)
    policy = CTVAMPolicy(aux_config())
    batch = tiny_batch(policy.config, batch_size=8)
    batch[OBS_ENV_STATE] = torch.randn(8, 6)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    first = policy(batch)[1]["aux_mse"]
    for _ in range(60):
        loss, info = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert info["aux_mse"] < 0.2 * first
    del batch[OBS_ENV_STATE]  # at run time only pixels, state and task go in
    with pytest.raises(KeyError, match="aux_target_key"):
        policy.train()(batch)
    assert policy.eval().select_action(batch).shape == (8, 4)


def test_aux_target_must_be_a_dataset_vector():
    with pytest.raises(ValueError, match="aux_target_key"):
        CTVAMPolicy(tiny_config(aux_target_key=OBS_ENV_STATE))


def test_plan_target_is_the_mean_action_of_each_window_with_windows_past_the_end_left_out():
    actions = torch.arange(2 * 8 * 2, dtype=torch.float32).view(2, 8, 2)  # 2 samples, 2 windows of 4
    is_pad = torch.zeros(2, 8, dtype=torch.bool)
    is_pad[0, 6:] = True  # sample 0 ends inside its second window, sample 1 before it
    is_pad[1, 4:] = True
    target, keep = plan_target(actions, is_pad, window=4)
    assert target.shape == keep.shape == (2, 4)
    assert target[0].tolist() == [3.0, 4.0, 9.0, 10.0]  # rows 0-3, then rows 4-5 only
    assert target[1, :2].tolist() == [19.0, 20.0] and keep[1].tolist() == [True, True, False, False]
    assert keep[0].all()


def test_the_plan_target_comes_from_the_actions_after_the_chunk_and_the_flow_from_the_chunk():
    policy = CTVAMPolicy(tiny_config(plan_target_horizon=3 * TINY["chunk_size"]))
    chunk = policy.config.chunk_size
    batch = tiny_batch(policy.config, batch_size=4)
    assert batch[ACTION].shape[1] == 3 * chunk and policy.model.perception is not None
    later = {**batch, ACTION: batch[ACTION].clone()}
    later[ACTION][:, chunk:] += 0.5  # another plan after the same chunk
    losses = []
    for b in (batch, later):
        torch.manual_seed(1)  # the same noise and flow times
        loss, info = policy(b)
        losses.append((loss.item() - info["aux_mse"], info["aux_mse"]))
    assert losses[0][0] == pytest.approx(losses[1][0], abs=1e-6) and losses[0][1] != pytest.approx(losses[1][1])
    with pytest.raises(ValueError, match=f"expected \\(B, {3 * chunk}, "):
        policy({**batch, ACTION: batch[ACTION][:, :chunk]})


def test_a_plan_window_shorter_than_the_chunk_starts_its_windows_inside_the_chunk():
    chunk = TINY["chunk_size"]
    window = chunk // 2
    policy = CTVAMPolicy(tiny_config(plan_target_horizon=2 * chunk, plan_target_window=window))
    assert policy.config.plan_target_dim == (2 * chunk // window - 1) * policy.config.action_feature.shape[0]
    batch = tiny_batch(policy.config, batch_size=4)
    assert batch[ACTION].shape[1] == 2 * chunk

    def aux_mse(actions_moved: slice) -> float:
        moved = {**batch, ACTION: batch[ACTION].clone()}
        moved[ACTION][:, actions_moved] += 0.5
        torch.manual_seed(1)  # the same noise and flow times
        return policy(moved)[1]["aux_mse"]

    # The chunk's later actions are a window of the target; its first window, the executed actions, is not.
    assert aux_mse(slice(window, chunk)) != pytest.approx(aux_mse(slice(0, 0)))
    assert aux_mse(slice(0, window)) == pytest.approx(aux_mse(slice(0, 0)))


@pytest.mark.parametrize("horizon", [4, 12])
def test_plan_target_horizon_must_be_a_multiple_of_the_chunk_above_it(horizon):
    with pytest.raises(ValueError, match="plan_target_horizon"):
        tiny_config(chunk_size=8, plan_target_horizon=horizon)
    with pytest.raises(ValueError, match=r"multiple of plan_target_window \(8\) above chunk_size \(16\)"):
        tiny_config(chunk_size=16, plan_target_window=8, plan_target_horizon=36)
    with pytest.raises(ValueError, match=r"plan_target_window \(16\) above chunk_size \(8\) and the window"):
        tiny_config(chunk_size=8, plan_target_window=16, plan_target_horizon=16)  # no window after the first


def test_plan_target_and_aux_target_are_exclusive():
    with pytest.raises(ValueError, match="set one of them"):
        tiny_config(plan_target_horizon=16, chunk_size=8, aux_target_key=OBS_ENV_STATE)


def test_fusing_only_the_wrist_patches_gives_the_fused_patches_of_all_tokens():
    """encode() leaves the wrist's class and register tokens out of the fusion (their fused values are
    dropped): right only while every query token's fusion is independent of the other queries."""
    torch.manual_seed(0)
    fusion = WristQueryFusion(32, 4, 64, n_blocks=2, dropout=0.0).eval()
    wrist, primary, prefix = torch.randn(3, 21, 32), torch.randn(3, 21, 32), 5
    with torch.no_grad():
        assert torch.allclose(fusion(wrist[:, prefix:], primary), fusion(wrist, primary)[:, prefix:], atol=1e-6)
