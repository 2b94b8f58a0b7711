"""inference_backend='openvino': parity with eager torch on the same weights and noise."""

import hashlib
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig

ov = pytest.importorskip("openvino", reason="the [openvino] extra: pip install 'lerobot_policy_ctvam[openvino]'")

from conftest import PRIMARY, default_sigint, tiny_batch, tiny_config
from lerobot_ctvam.sampling.flow import uniform_noise
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime import openvino_backend
from lerobot_ctvam.runtime.openvino_backend import OpenVINOCTVAM, cpu_capabilities, graph_cache_root, weights_digest

pytestmark = pytest.mark.slow  # OpenVINO conversions, 4-10 s each

H, D = 8, 4  # the tiny config's chunk and action dims
HAS_BF16 = "BF16" in cpu_capabilities()


def observation(config, batch_size: int = 1) -> dict[str, torch.Tensor]:
    batch = tiny_batch(config, batch_size=batch_size, seed=3)
    return {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}


def pair(**overrides) -> tuple[CTVAMPolicy, CTVAMPolicy]:
    """An eager policy and an OpenVINO one with the same weights."""
    torch.manual_seed(0)
    eager = CTVAMPolicy(tiny_config(**overrides))
    fast = CTVAMPolicy(tiny_config(inference_backend="openvino", **overrides))
    fast.load_state_dict(eager.state_dict())
    return eager, fast


def chunk(policy, obs, noise, **kwargs):
    policy.reset()
    return policy.predict_action_chunk(obs, noise=noise.clone(), **kwargs)


@pytest.fixture(scope="module")
def policies():
    return pair()


def test_memory_and_velocity_match_eager(policies):
    eager, _ = policies
    model = eager.model.eval()
    backend = OpenVINOCTVAM(model, "f32")
    obs = eager._observation(eager._remember(observation(eager.config)))
    with torch.no_grad():
        memory, converted = model.encode(obs), backend.encode(obs)
        for layer, layer_ov in zip(memory, converted, strict=True):
            for stream in layer:
                for t, t_ov in zip(layer[stream], layer_ov[stream], strict=True):
                    assert (t - t_ov).abs().max() <= 1e-4, stream
        actions = torch.rand(1, H, D) * 2 - 1
        for tau in (0.0, 0.5, 0.875):
            tau = torch.full((1,), tau)
            gap = (model.velocity(actions, tau, memory) - backend.velocity(actions, tau, memory)).abs().max()
            assert gap <= 1e-4
    assert backend.startup_s > 0


def test_each_chunk_s_steps_read_that_chunk_s_memory(policies):
    """The memory K/V is bound to the velocity graph once per chunk, in place: a velocity step after another
    chunk's steps must read its own memory, not the one bound before."""
    eager, _ = policies
    model = eager.model.eval()
    backend = OpenVINOCTVAM(model, "f32")
    first = eager._observation(eager._remember(observation(eager.config)))
    eager.reset()
    second_batch = tiny_batch(eager.config, batch_size=1, seed=11)
    second = eager._observation(eager._remember({k: v for k, v in second_batch.items() if k not in ("action", "action_is_pad")}))
    actions, tau = torch.rand(1, H, D) * 2 - 1, torch.full((1,), 0.5)
    with torch.no_grad():
        memories = [backend.encode(obs) for obs in (first, second)]
        expected = [model.velocity(actions, tau, memory) for memory in memories]
        assert (expected[0] - expected[1]).abs().max() > 1e-3  # the two chunks' memories differ
        for i in (0, 1, 0, 1):
            assert (backend.velocity(actions, tau, memories[i]) - expected[i]).abs().max() <= 1e-4, i


def test_every_join_runs_on_one_velocity_graph(policies):
    """A flow time per action (the trained join's clean prefix) needs no graph of its own: converting one at
    the first chunk that needs it takes seconds in the middle of a rollout, and LeRobot's engine starves."""
    eager, _ = policies
    model = eager.model.eval()
    backend = OpenVINOCTVAM(model, "f32")
    obs = eager._observation(eager._remember(observation(eager.config)))
    with torch.no_grad():
        memory = backend.encode(obs)
        actions = torch.rand(1, H, D) * 2 - 1
        per_chunk = backend.velocity(actions, torch.full((1,), 0.5), memory)
        clean_prefix = torch.full((1, H), 0.5)
        clean_prefix[:, :3] = 1.0
        gap = (backend.velocity(actions, clean_prefix, memory) - model.velocity(actions, clean_prefix, memory)).abs().max()
        assert gap <= 1e-4
        assert (per_chunk - model.velocity(actions, torch.full((1,), 0.5), memory)).abs().max() <= 1e-4
    assert backend.converted == 2  # the encoder and one velocity step


def test_the_chunk_matches_eager_and_the_fci_overlap_stays_exact(policies):
    eager, fast = policies
    obs, noise = observation(eager.config), uniform_noise((1, H, D))
    assert (chunk(eager, obs, noise) - chunk(fast, obs, noise)).abs().max() <= 1e-3
    leftover = torch.rand(5, D) * 2 - 1
    for inpainting in ("fci", "hard"):
        joined = chunk(fast, obs, noise, prev_chunk_left_over=leftover, inference_delay=3, inpainting=inpainting)
        assert torch.equal(joined[0, :2], leftover[:2])  # the 2 sure to run at LeRobot's delay of 3
        reference = chunk(eager, obs, noise, prev_chunk_left_over=leftover, inference_delay=3, inpainting=inpainting)
        assert (joined - reference).abs().max() <= 1e-3


def test_one_camera_and_a_batch_of_three():
    eager, fast = pair(cameras=(PRIMARY,))
    obs, noise = observation(eager.config, batch_size=3), uniform_noise((3, H, D))
    assert (chunk(eager, obs, noise) - chunk(fast, obs, noise)).abs().max() <= 1e-3


def test_training_drops_the_converted_graphs():
    """The graphs hold the weights they were converted from: after training, the new weights must act."""
    eager, fast = pair()
    obs, noise = observation(eager.config), uniform_noise((1, H, D))
    chunk(fast, obs, noise)  # converts
    fast.train()
    with torch.no_grad():
        for p_fast, p_eager in zip(fast.parameters(), eager.parameters(), strict=True):
            p_fast.add_(0.05)
            p_eager.add_(0.05)
    assert (chunk(eager, obs, noise) - chunk(fast, obs, noise)).abs().max() <= 1e-3


def test_a_loaded_checkpoint_runs_its_own_weights(tmp_path):
    eager, _ = pair()
    eager.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.inference_backend = "openvino"  # as --policy.path=... --policy.inference_backend=openvino sets it
    fast = CTVAMPolicy.from_pretrained(tmp_path, config=config)
    obs, noise = observation(eager.config), uniform_noise((1, H, D))
    assert (chunk(eager, obs, noise) - chunk(fast, obs, noise)).abs().max() <= 1e-3


def sampled(model, obs, noise, runtime=None) -> torch.Tensor:
    with torch.no_grad():
        return model.sample(obs, noise=noise.clone(), runtime=runtime)


def test_saved_graphs_are_compiled_again_instead_of_traced(tmp_path, monkeypatch):
    eager, _ = pair()
    model = eager.model.eval()
    obs, noise = eager._observation(eager._remember(observation(eager.config))), uniform_noise((1, H, D))
    first = OpenVINOCTVAM(model, "f32", tmp_path)
    reference = sampled(model, obs, noise, first)
    assert first.converted == 2 and len(list(tmp_path.rglob("*.xml"))) == 2  # the encoder and a velocity step

    def no_tracing(*args, **kwargs):
        raise AssertionError("a saved graph was traced again")

    monkeypatch.setattr(ov, "convert_model", no_tracing)
    second = OpenVINOCTVAM(model, "f32", tmp_path)  # a later process with the same weights
    assert torch.equal(sampled(model, obs, noise, second), reference)
    assert second.converted == 0


def test_a_deep_decoder_has_saved_graphs_too(tmp_path):
    """Six decoder layers (the paper preset's) give the velocity step 38 inputs: their shapes must not
    make the file name too long for the file system."""
    eager, _ = pair(backbone_num_layers=6, visual_layers=[1, 2, 3, 4, 5, 6])
    model = eager.model.eval()
    obs, noise = eager._observation(eager._remember(observation(eager.config))), uniform_noise((1, H, D))
    backend = OpenVINOCTVAM(model, "f32", tmp_path)
    assert (sampled(model, obs, noise, backend) - sampled(model, obs, noise)).abs().max() <= 1e-3
    assert len(list(tmp_path.rglob("*.xml"))) == 2


def test_other_weights_are_converted_instead_of_served_a_saved_graph(tmp_path):
    eager, _ = pair()
    model = eager.model.eval()
    obs, noise = eager._observation(eager._remember(observation(eager.config))), uniform_noise((1, H, D))
    sampled(model, obs, noise, OpenVINOCTVAM(model, "f32", tmp_path))
    with torch.no_grad():
        model.head.bias.add_(0.5)  # fine-tuned weights, same architecture and config
    retrained = OpenVINOCTVAM(model, "f32", tmp_path)
    assert (sampled(model, obs, noise, retrained) - sampled(model, obs, noise)).abs().max() <= 1e-3
    assert retrained.converted == 2


def test_the_weights_are_hashed_again_only_after_a_write(monkeypatch):
    model = pair()[0].model
    original = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    hashes = []
    monkeypatch.setattr(openvino_backend, "hashlib", SimpleNamespace(sha256=lambda: hashes.append(1) or hashlib.sha256()))
    first = weights_digest(model)
    assert weights_digest(model) == weights_digest(model) == first and len(hashes) == 1
    with torch.no_grad():
        model.head.bias.add_(0.5)
    assert weights_digest(model) != first and len(hashes) == 2
    model.load_state_dict(original)
    assert weights_digest(model) == first and len(hashes) == 3


def test_a_cache_that_cannot_be_written_only_costs_the_conversion(tmp_path, caplog):
    eager, _ = pair()
    model = eager.model.eval()
    obs, noise = eager._observation(eager._remember(observation(eager.config))), uniform_noise((1, H, D))
    (tmp_path / "home").write_text("a file where the cache folder would go")
    backend = OpenVINOCTVAM(model, "f32", tmp_path / "home" / "ctvam_openvino")
    assert (sampled(model, obs, noise, backend) - sampled(model, obs, noise)).abs().max() <= 1e-3
    assert "cannot keep the OpenVINO graph" in caplog.text


def test_a_checkpoint_loaded_again_uses_its_saved_graphs(tmp_path):
    eager, _ = pair(num_inference_steps=3)  # a config of its own: no other test converted it
    eager.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.inference_backend = "openvino"
    first = CTVAMPolicy.from_pretrained(tmp_path, config=config)
    again = CTVAMPolicy.from_pretrained(tmp_path, config=config)
    assert first._openvino["f32"].converted == 2 and again._openvino["f32"].converted == 0
    assert again._openvino["f32"]._graph_dir.parent == graph_cache_root()
    obs, noise = observation(eager.config), uniform_noise((1, H, D))
    assert torch.equal(chunk(first, obs, noise), chunk(again, obs, noise))


@pytest.mark.skipif(not HAS_BF16, reason="this CPU has no bf16 units (OpenVINO reports no BF16 capability)")
def test_bf16_chunk_is_within_bounds():
    eager, _ = pair()
    fast = CTVAMPolicy(tiny_config(inference_backend="openvino_bf16"))
    fast.load_state_dict(eager.state_dict())
    obs, noise = observation(eager.config), uniform_noise((1, H, D))
    assert (chunk(eager, obs, noise) - chunk(fast, obs, noise)).abs().max() <= 5e-2


@pytest.mark.skipif(HAS_BF16, reason="this CPU has bf16 units")
def test_bf16_without_bf16_units_is_refused_by_name():
    eager, _ = pair()
    fast = CTVAMPolicy(tiny_config(inference_backend="openvino_bf16"))
    with pytest.raises(RuntimeError, match="no bf16 instructions.*inference_backend='openvino'"):
        chunk(fast, observation(eager.config), uniform_noise((1, H, D)))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(inference_backend="onnx"), "inference_backend must be"),
        (dict(inference_backend="openvino", inference_autocast_bf16=True), "openvino_bf16"),
    ],
)
def test_bad_backend_settings_are_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**overrides)


# A process that ran OpenVINO graphs and let them go, then takes a signal (Ctrl-C).
INTERRUPTED_AFTER_OPENVINO = """
import gc, os, signal, sys, time
sys.path.insert(0, {tests!r})
from conftest import tiny_batch, tiny_config
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
for _ in range(2):
    policy = CTVAMPolicy(tiny_config(inference_backend="openvino")).eval()
    batch = tiny_batch(policy.config, batch_size=1)
    policy.predict_action_chunk({{k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}})
    del policy
    gc.collect()
try:
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(5)
except KeyboardInterrupt:
    print("interrupted")
"""


def test_a_signal_after_the_graphs_are_released_is_a_keyboard_interrupt_not_a_crash():
    """Each OpenVINO Core's CPU plugin puts an alternate signal stack on the thread and gives back the one it
    found when it goes: Cores released in the order they were made left the thread on a freed stack, and
    the next signal killed the process with SIGSEGV instead of raising KeyboardInterrupt."""
    child = INTERRUPTED_AFTER_OPENVINO.format(tests=str(Path(__file__).parent))
    done = subprocess.run(
        [sys.executable, "-c", child], capture_output=True, text=True, timeout=240, preexec_fn=default_sigint
    )
    assert done.returncode == 0 and "interrupted" in done.stdout, (done.returncode, done.stderr[-2000:])
