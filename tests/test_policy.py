"""CTVAMPolicy as LeRobot sees it: factory, processors, bad inputs, action queue, checkpoints, model card."""

import json
import shutil

import pytest
import torch
import yaml
from huggingface_hub import ModelCard
from huggingface_hub import constants as hub_constants
from lerobot.common.train_utils import generate_model_card
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_policy, make_policy_config, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE

from conftest import IMAGE, PRIMARY, STATE_DIM, TASKS, TINY, WRIST, tiny_batch, tiny_config
from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.processor_ctvam import OBS_TASK_ID
from lerobot_ctvam.sampling.flow import uniform_noise


@pytest.fixture(scope="module")
def trained(tiny_dataset):
    """A policy and processors made by LeRobot's factory from the tiny dataset, as lerobot-train does."""
    meta = LeRobotDatasetMetadata("local/tiny", root=tiny_dataset)
    cfg = make_policy_config("ctvam", **{**TINY, "image_size": IMAGE})
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    return policy, pre, post, LeRobotDataset("local/tiny", root=tiny_dataset)


def raw_batch(dataset, indices=(0, 13, 30)):
    items = [dataset[i] for i in indices]
    batch = {k: torch.stack([it[k] for it in items]) for k in (PRIMARY, WRIST, OBS_STATE)}
    batch["task"] = [it["task"] for it in items]
    return batch


def test_factory_knows_ctvam():
    assert get_policy_class("ctvam") is CTVAMPolicy
    assert isinstance(make_policy_config("ctvam", device="cpu"), CTVAMConfig)


def test_policy_from_dataset_uses_its_tasks_and_cameras(trained):
    policy, *_ = trained
    assert policy.config.tasks == TASKS
    assert (policy.primary_key, policy.wrist_key) == (PRIMARY, WRIST)


def test_preprocessor_maps_tasks_resizes_and_normalises(trained):
    policy, pre, _, dataset = trained
    batch = pre(raw_batch(dataset))
    assert batch[OBS_TASK_ID].tolist() == [TASKS.index(dataset[i]["task"]) for i in (0, 13, 30)]
    assert batch[PRIMARY].shape == (3, 3, IMAGE, IMAGE)  # recorded at 48 px, resized for the backbone
    # ImageNet normalisation per channel, whatever the dataset's own image statistics.
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    raw = torch.nn.functional.interpolate(raw_batch(dataset)[PRIMARY], size=(IMAGE, IMAGE), mode="bilinear", antialias=True)
    expected = (raw.clamp(0, 1) - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)
    torch.testing.assert_close(batch[PRIMARY], expected, atol=1e-4, rtol=0)
    train = pre({**raw_batch(dataset), ACTION: torch.stack([dataset[i][ACTION] for i in (0, 13, 30)])})
    assert train[ACTION].abs().max() <= 1 + 1e-5  # MIN_MAX to [-1, 1], the support of the flow noise


def test_unknown_task_lists_the_known_ones(trained):
    _, pre, _, dataset = trained
    batch = raw_batch(dataset)
    batch["task"] = ["juggle"] * 3
    with pytest.raises(ValueError, match=r"Unknown task\(s\) \['juggle'\].*reach the target"):
        pre(batch)


def test_select_action_gives_finite_actions_of_the_dataset_shape(trained):
    policy, pre, post, dataset = trained
    policy.reset()
    actions = post(policy.select_action(pre(raw_batch(dataset))))
    assert actions.shape == (3, 4) and torch.isfinite(actions).all()


@pytest.mark.parametrize(
    "corrupt, error",
    [
        (lambda b: b.pop(WRIST), r"missing \['observation.images.wrist'\]"),
        (lambda b: b.__setitem__(PRIMARY, torch.zeros(3, 3, 20, 20)), "expects \\(B, 3, 32, 32\\)"),
        (lambda b: b[OBS_STATE].__setitem__((0, 1), float("nan")), "observation.state' contains NaN"),
        (lambda b: b.__setitem__(OBS_STATE, torch.zeros(3, STATE_DIM + 1)), "'observation.state' has shape"),
        (lambda b: b.__setitem__(OBS_TASK_ID, torch.tensor([0, 1, 7])), "out of range"),
        (lambda b: b.pop(OBS_TASK_ID), "CT-VAM preprocessor"),
        (lambda b: b.__setitem__(OBS_STATE, torch.full((3, STATE_DIM), 3e38)), r"NaN or inf: .*\|x\| = 3e\+38"),
    ],
)
def test_bad_inputs_give_clear_errors(corrupt, error):
    policy = CTVAMPolicy(tiny_config())
    batch = tiny_batch(policy.config)
    corrupt(batch)
    with pytest.raises((ValueError, KeyError), match=error):
        policy.select_action(batch)


def test_select_action_serves_a_chunk_then_resamples():
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config(n_action_steps=5))
    batch = tiny_batch(policy.config, batch_size=2)
    calls = []
    sample = policy._sample
    policy._sample = lambda *a, **k: calls.append(1) or sample(*a, **k)
    torch.manual_seed(1)
    chunk = policy.predict_action_chunk(batch)
    policy.reset()
    calls.clear()
    torch.manual_seed(1)
    served = torch.stack([policy.select_action(batch) for _ in range(5)], dim=1)
    torch.testing.assert_close(served, chunk[:, :5])
    assert len(calls) == 1
    policy.select_action(batch)
    assert len(calls) == 2
    policy.reset()
    assert len(policy._action_queue) == 0


@pytest.mark.parametrize("path", ["predict_action_chunk", "select_action", "fci"])
def test_sampling_starts_at_the_scaled_noise(path):
    """inference_noise_scale s: every sampling path starts the flow at s x the noise (FCI's overlap path
    too), and s = 0 gives one chunk per observation whatever the noise."""
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config(inference_noise_scale=0.5))
    batch = tiny_batch(policy.config, batch_size=2)
    noise = uniform_noise((2, 8, policy.action_dim))
    leftover = torch.rand(2, 3, policy.action_dim) * 2 - 1

    def chunk(scale: float, noise: torch.Tensor) -> torch.Tensor:
        policy.config.inference_noise_scale = scale
        policy.reset()
        if path == "select_action":
            return torch.stack([policy.select_action(batch, noise=noise) for _ in range(8)], dim=1)
        join = dict(prev_chunk_left_over=leftover, inference_delay=3, inpainting="fci") if path == "fci" else {}
        return policy.predict_action_chunk(batch, noise=noise, **join)

    torch.testing.assert_close(chunk(0.5, noise), chunk(1.0, 0.5 * noise), rtol=0, atol=0)
    assert not torch.allclose(chunk(0.5, noise), chunk(1.0, noise))
    torch.testing.assert_close(chunk(0.0, noise), chunk(0.0, -noise), rtol=0, atol=0)


def test_camera_key_conventions():
    libero = tiny_config(cameras=("observation.images.image", "observation.images.image2"))
    assert libero.camera_keys == ("observation.images.image", "observation.images.image2")
    single = CTVAMPolicy(tiny_config(cameras=(PRIMARY,)))
    assert single.wrist_key is None and single(tiny_batch(single.config))[0].isfinite()
    explicit = tiny_config(cameras=("observation.images.a", "observation.images.b"), wrist_image_key="observation.images.a")
    assert explicit.camera_keys == ("observation.images.b", "observation.images.a")
    with pytest.raises(ValueError, match="which of the cameras"):
        CTVAMPolicy(tiny_config(cameras=("observation.images.a", "observation.images.b")))
    with pytest.raises(ValueError, match="exactly one primary and one wrist view"):
        CTVAMPolicy(tiny_config(cameras=(PRIMARY, WRIST, "observation.images.top")))
    with pytest.raises(ValueError, match="is not a camera"):
        CTVAMPolicy(tiny_config(wrist_image_key="observation.images.nope"))


def test_missing_task_vocabulary_is_refused():
    with pytest.raises(ValueError, match="task vocabulary"):
        CTVAMPolicy(tiny_config(tasks=[]))


def chunk_after_seed(policy, pre, batch, seed=7):
    policy.reset()
    torch.manual_seed(seed)
    return policy.predict_action_chunk(pre(dict(batch)))


def test_checkpoint_round_trip_reproduces_actions(trained, tmp_path):
    policy, pre, post, dataset = trained
    batch = raw_batch(dataset)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        p.name for p in tmp_path.iterdir()
    }
    assert not list(tmp_path.glob("*.bin")) and not list(tmp_path.glob("*.pt"))  # no pickle
    loaded = CTVAMPolicy.from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    assert loaded.config.tasks == TASKS
    expected = post(chunk_after_seed(policy, pre, batch))
    torch.testing.assert_close(post2(chunk_after_seed(loaded, pre2, batch)), expected, rtol=0, atol=0)


def test_loading_by_repo_id_from_hub_cache_offline(trained, tmp_path, monkeypatch):
    """With HF_HUB_OFFLINE=1 a repo id resolves from the Hub cache layout (models--user--name/snapshots/...)."""
    policy, pre, post, dataset = trained
    snapshot = tmp_path / "hub" / "models--me--ctvam_tiny" / "snapshots" / ("a" * 40)
    policy.save_pretrained(snapshot)
    pre.save_pretrained(snapshot)
    post.save_pretrained(snapshot)
    (tmp_path / "hub" / "models--me--ctvam_tiny" / "refs").mkdir()
    (tmp_path / "hub" / "models--me--ctvam_tiny" / "refs" / "main").write_text("a" * 40)
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    assert hub_constants.HF_HUB_OFFLINE
    loaded = CTVAMPolicy.from_pretrained("me/ctvam_tiny")
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path="me/ctvam_tiny")
    batch = raw_batch(dataset)
    torch.testing.assert_close(
        post2(chunk_after_seed(loaded, pre2, batch)), post(chunk_after_seed(policy, pre, batch)), rtol=0, atol=0
    )


@pytest.mark.parametrize(
    "switches",
    [
        {"attention": "plain"},
        {"attention": "shared_softmax"},
        {"learnable_action_queries": False},
        {"num_action_queries": 4},
        {"backbone_conv_stem": True},
        {"num_keypoints": 4},
    ],
)
def test_every_ablation_round_trips_through_a_checkpoint(switches, tmp_path):
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config(**switches)).eval()
    policy.save_pretrained(tmp_path)
    loaded = CTVAMPolicy.from_pretrained(tmp_path).eval()
    batch = tiny_batch(policy.config, batch_size=2)
    noise = torch.rand(2, policy.config.chunk_size, 4) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict_action_chunk(batch, noise=noise), policy.predict_action_chunk(batch, noise=noise))


def test_incompatible_checkpoint_is_refused(trained, tmp_path):
    policy, *_ = trained
    policy.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["dim_model"] = 64
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="Incompatible CT-VAM checkpoint.*shape mismatches"):
        CTVAMPolicy.from_pretrained(tmp_path)


def test_checkpoint_does_not_refetch_the_pretrained_backbone(tmp_path):
    """A checkpoint trained from a pretrained backbone loads even when that backbone is gone, and acts the same."""
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    backbone_dir = tmp_path / "dinov3"
    vit = DINOv3ViTConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=48,
                          hidden_act="silu", use_gated_mlp=True, layer_norm_eps=1e-6, rope_theta=50.0, patch_size=8)
    DINOv3ViTModel(vit).save_pretrained(backbone_dir)
    policy = CTVAMPolicy(tiny_config(vision_backbone=str(backbone_dir))).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    shutil.rmtree(backbone_dir)
    loaded = CTVAMPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.model.backbone.frozen
    for a, b in zip(policy.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    images = torch.randn(2, 3, IMAGE, IMAGE)
    with torch.no_grad():  # the same architecture (SiLU, eps, RoPE theta), so the same features bit for bit
        torch.testing.assert_close(loaded.model.backbone(images), policy.model.backbone(images), rtol=0, atol=0)


def test_model_card_renders_offline(trained, monkeypatch):
    """The card LeRobot renders from a ctvam config (what it pushes with the checkpoint) has valid metadata.

    ModelCard.validate asks the Hub's validation service; offline, the card's YAML is checked locally.
    """
    checked = []

    def validate_locally(card, repo_type=None):
        data = yaml.safe_load(str(card).split("---")[1])
        assert data["library_name"] == "lerobot" and "ctvam" in data["tags"]
        checked.append(data)

    monkeypatch.setattr(ModelCard, "validate", validate_locally)
    policy, *_ = trained
    meta = LeRobotDatasetMetadata("local/tiny", root=trained[3].root)
    text = str(generate_model_card(policy.config, dataset_meta=meta))
    assert checked and "local/tiny" in text and "reach the target" in text


def test_features_must_be_usable():
    features = {PRIMARY: PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE))}
    with pytest.raises(ValueError, match="proprioceptive state"):
        CTVAMPolicy(CTVAMConfig(**TINY, tasks=TASKS, input_features=features,
                                output_features={ACTION: PolicyFeature(FeatureType.ACTION, (4,))}))


def test_bf16_autocast_sampling_is_close_to_fp32():
    torch.manual_seed(0)
    policy = CTVAMPolicy(tiny_config())
    batch = tiny_batch(policy.config, batch_size=2)
    noise = torch.rand(2, 8, 4) * 2 - 1
    fp32 = policy.predict_action_chunk(batch, noise=noise)
    policy.reset()
    policy.config.inference_autocast_bf16 = True
    bf16 = policy.predict_action_chunk(batch, noise=noise)
    assert bf16.dtype == torch.float32 and torch.isfinite(bf16).all()
    assert (bf16 - fp32).abs().max() < 0.1


def test_processors_of_another_checkpoint_are_refused(tmp_path):
    """Another task order permutes the one-hot ids, another action dim rescales the actions: both refused."""
    policy = CTVAMPolicy(tiny_config())
    batch = {PRIMARY: torch.rand(2, 3, IMAGE, IMAGE), WRIST: torch.rand(2, 3, IMAGE, IMAGE), OBS_STATE: torch.randn(2, STATE_DIM)}
    batch["task"] = TASKS[:2]
    reordered, _ = make_pre_post_processors(tiny_config(tasks=TASKS[::-1]))
    with pytest.raises(ValueError, match=r"does not belong to this CT-VAM policy: .*task vocabulary"):
        policy.select_action(reordered(dict(batch)))
    other_action = tiny_config()
    other_action.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (7,))}
    wider, _ = make_pre_post_processors(other_action)
    with pytest.raises(ValueError, match=r"feature shapes \(action: \[7\] vs \[4\]"):
        policy.select_action(wider(dict(batch)))
    own, _ = make_pre_post_processors(policy.config)
    assert policy.select_action(own(dict(batch))).shape == (2, 4)


def test_checkpoint_with_edited_config_or_foreign_preprocessor_is_refused(tmp_path):
    policy = CTVAMPolicy(tiny_config())
    policy.save_pretrained(tmp_path)
    make_pre_post_processors(policy.config)[0].save_pretrained(tmp_path)
    CTVAMPolicy.from_pretrained(tmp_path)  # its own processors: fine
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "tasks": config["tasks"][::-1]}))
    with pytest.raises(ValueError, match="trained for another task vocabulary"):
        CTVAMPolicy.from_pretrained(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(config))
    make_pre_post_processors(tiny_config(tasks=TASKS[:2]))[0].save_pretrained(tmp_path)
    with pytest.raises(ValueError, match=r"policy_preprocessor.json does not belong"):
        CTVAMPolicy.from_pretrained(tmp_path)


def test_weights_that_are_not_a_readable_file_are_named(tmp_path):
    policy = CTVAMPolicy(tiny_config())
    policy.save_pretrained(tmp_path)
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match=rf"Cannot read the CT-VAM weights {weights}"):
        CTVAMPolicy.from_pretrained(tmp_path)
    weights.unlink()
    weights.mkdir()
    with pytest.raises(FileNotFoundError, match=rf"{tmp_path} holds neither model.safetensors"):  # LeRobot's check
        CTVAMPolicy.from_pretrained(tmp_path)


def test_loading_goes_through_lerobots_device_resolution(tmp_path, monkeypatch):
    """LeRobot's loader picks each rank's device; the CT-VAM checks must not bypass it."""
    import lerobot.policies.pretrained as pretrained

    asked = []
    resolve = pretrained.resolve_safetensors_device
    monkeypatch.setattr(pretrained, "resolve_safetensors_device", lambda device: asked.append(device) or resolve(device))
    policy = CTVAMPolicy(tiny_config())
    policy.save_pretrained(tmp_path)
    loaded = CTVAMPolicy.from_pretrained(tmp_path)
    assert asked == ["cpu"]
    for a, b in zip(policy.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
