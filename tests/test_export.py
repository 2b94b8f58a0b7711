"""ctvam-export: the exported folder runs without torch or LeRobot and gives the policy's chunks."""

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("openvino", reason="the [openvino] extra: pip install 'lerobot_policy_ctvam[openvino]'")

from conftest import write_fetch_checkpoint
from lerobot_ctvam.cli.export import main as export_main
from lerobot_ctvam.modeling_ctvam import CTVAMPolicy
from lerobot_ctvam.runtime import int8_success

pytestmark = pytest.mark.slow  # two OpenVINO conversions and a subprocess, about 15 s

# Run as the onboard computer would: torch, LeRobot, transformers and this package cannot be imported.
WITHOUT_TORCH = """
import json
import sys
for name in ("torch", "lerobot", "transformers", "lerobot_ctvam", "safetensors"):
    sys.modules[name] = None
sys.path.insert(0, sys.argv[1])
import numpy as np
import ctvam_runner
gaps = ctvam_runner.check(sys.argv[1])
runner = ctvam_runner.CTVAMRunner(sys.argv[1])
observation = {key: np.zeros((runner.image_size, runner.image_size, 3), np.uint8) for key in runner.camera_keys}
observation[runner.state_key] = np.zeros(len(runner._affine[runner.state_key][0]), np.float32)
chunk = runner.predict_chunk(observation, runner.tasks[0])
torch_missing = False
try:
    import torch
except ImportError:
    torch_missing = True
print(json.dumps({"gaps": gaps, "chunk_shape": list(chunk.shape), "torch_missing": torch_missing}))
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    # A trained-looking normaliser: statistics away from 0 / 1, so that a wrong affine map shows.
    # Half the noise as the flow's start, so that a runner that does not scale it shows.
    checkpoint = write_fetch_checkpoint(root / "checkpoint", task="push", n_obs_steps=2, inference_noise_scale=0.5)
    stats_file = next(checkpoint.glob("policy_postprocessor*.safetensors"))
    from safetensors.torch import load_file, save_file

    stats = load_file(stats_file)
    stats = {k: v * 0.5 + 0.25 if k.startswith("action.") else v for k, v in stats.items()}
    save_file(stats, stats_file)
    export_main([f"--policy.path={checkpoint}", f"--output={root / 'export'}"])
    return root / "export"


def test_the_export_folder_holds_the_graphs_the_statistics_and_the_runner(exported):
    names = {p.name for p in exported.iterdir()}
    assert {"encoder.xml", "encoder.bin", "velocity.xml", "velocity.bin", "ctvam_runner.py", "ctvam_export.json"} <= names
    spec = json.loads((exported / "ctvam_export.json").read_text())
    assert spec["n_obs_steps"] == 2 and spec["tasks"] == ["push the block to the red target"]
    center, scale = spec["affine"]["action"]
    assert np.allclose(center, 0.25) and np.allclose(scale, 2.0)  # min -0.25, max 0.75


def test_the_runner_gives_the_policys_chunks_with_every_join_without_torch(exported):
    result = subprocess.run(
        [sys.executable, "-c", WITHOUT_TORCH, str(exported)], capture_output=True, text=True, timeout=300, cwd=exported
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["torch_missing"]
    assert report["chunk_shape"] == [8, 4]
    assert set(report["gaps"]) == {"first chunk", "fci", "hard", "none"}
    assert max(report["gaps"].values()) <= 1e-5, report["gaps"]


def test_a_checkpoint_whose_backend_moves_the_actions_exports_fp32_s_chunks(tmp_path):
    """The runner's check compares against eager fp32 whatever backend the checkpoint names (`auto` may take
    bf16 or int8 at load): exporting refuses gaps over the runner's tolerance."""
    pytest.importorskip("nncf")
    checkpoint = write_fetch_checkpoint(tmp_path / "checkpoint", task="push", inference_backend="openvino_int8")
    export_main([f"--policy.path={checkpoint}", f"--output={tmp_path / 'export'}"])


def test_an_int8_export_needs_a_passing_success_check_and_runs_the_int8_policy_s_chunks(tmp_path):
    pytest.importorskip("nncf")
    checkpoint = write_fetch_checkpoint(tmp_path / "checkpoint", task="push")
    args = [f"--policy.path={checkpoint}", f"--output={tmp_path / 'export'}", "--weights=int8"]
    with pytest.raises(SystemExit, match="no int8 success check with this checkpoint.*ctvam-bench int8-check"):
        export_main(args)
    model = CTVAMPolicy.from_pretrained(checkpoint).model
    check = int8_success.record(model, {"push": {"fp32": [1, 2], "int8": [1, 2]}})
    (checkpoint / int8_success.CHECK_FILE).write_text(json.dumps(check))
    export_main(args)  # exits where the runner's chunks are off the int8 policy's by more than the tolerance
    assert json.loads((tmp_path / "export" / "ctvam_export.json").read_text())["weights"] == "int8"
    assert 'element_type="u8"' in (tmp_path / "export" / "encoder.xml").read_text()  # int8 weights, not fp32


def test_the_runner_names_a_frame_of_the_wrong_size(exported):
    sys.path.insert(0, str(exported))
    try:
        import ctvam_runner
    finally:
        sys.path.remove(str(exported))
    runner = ctvam_runner.CTVAMRunner(exported)
    observation = {key: np.zeros((64, 48, 3), np.uint8) for key in runner.camera_keys}
    observation[runner.state_key] = np.zeros(len(runner._affine[runner.state_key][0]), np.float32)
    with pytest.raises(ValueError, match=r"Camera 'observation.images.external' has shape \(64, 48, 3\)"):
        runner.predict_chunk(observation, runner.tasks[0])
    with pytest.raises(ValueError, match="Unknown task 'fly'"):
        runner.predict_chunk(observation, "fly")
