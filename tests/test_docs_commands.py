"""Every `lerobot-train`, `lerobot-eval`, `lerobot-rollout`, `lerobot-policy-server` and `ctvam-*` command in README.md and docs/
parses with the real CLI parsers (LeRobot's path-argument filtering, then draccus or argparse) and passes
the config validation its program runs before it starts (``TrainPipelineConfig.validate``, the policy config
loaded from ``--policy.path``); nothing trains or rolls out, so a documented command cannot rot."""

import re
import shlex
import sys
from pathlib import Path

import draccus
import pytest
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.configs.parser import filter_path_args
from lerobot.configs.train import TrainPipelineConfig
from lerobot.remote_inference import ServerConfig
from lerobot.rollout.configs import RolloutConfig
from lerobot.scripts import lerobot_rollout  # noqa: F401  (registers LeRobot's robots, as the CLI does)

from conftest import write_fetch_checkpoint
from lerobot_ctvam.bench import cli as bench
from lerobot_ctvam.cli import export
from lerobot_ctvam.cli.eval_async import AsyncEvalConfig
from lerobot_ctvam.envs.record import RecordConfig

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = {
    "lerobot-train": TrainPipelineConfig,
    "lerobot-eval": EvalPipelineConfig,
    "ctvam-record": RecordConfig,
    "ctvam-eval-async": AsyncEvalConfig,
    "lerobot-rollout": RolloutConfig,
    "lerobot-policy-server": ServerConfig,
}
ARGPARSE = {"ctvam-bench": bench.build_parser, "ctvam-export": export.build_parser}
FENCE = re.compile(r"```(?:bash|sh|shell)\n(.*?)```", re.DOTALL)


def documented_commands() -> list[tuple[str, list[str]]]:
    commands = []
    # results.md is the log of what was run at the time (flags of its day), not a guide to follow
    guides = [doc for doc in sorted((ROOT / "docs").glob("*.md")) if doc.name != "results.md"]
    for doc in [ROOT / "README.md", *guides]:
        for block in FENCE.findall(doc.read_text()):
            for line in block.replace("\\\n", " ").splitlines():
                words = shlex.split(line, comments=True)
                while words and re.fullmatch(r"[A-Z_]+=\S*", words[0]):  # leading VAR=value assignments
                    words.pop(0)
                if words and words[0] in {*CONFIGS, *ARGPARSE}:
                    commands.append((f"{doc.name}: {' '.join(words)[:90]}", words))
    return commands


COMMANDS = documented_commands()
pytestmark = pytest.mark.slow  # about 4 s a command (LeRobot's config machinery, a checkpoint written for each)


def test_the_docs_have_commands_of_every_kind():
    assert {words[0] for _, words in COMMANDS} == {*CONFIGS, *ARGPARSE}


@pytest.mark.parametrize("words", [w for _, w in COMMANDS], ids=[name for name, _ in COMMANDS])
def test_documented_command_parses(words, tmp_path, monkeypatch):
    program, args = words[0], words[1:]
    if any(a.startswith("--policy.path=") for a in args):  # LeRobot loads that config while parsing or
        # validating: a real checkpoint of the Fetch suite's features stands in
        checkpoint = write_fetch_checkpoint(tmp_path / "ckpt", task="push")
        args = [f"--policy.path={checkpoint}" if a.startswith("--policy.path=") else a for a in args]
    monkeypatch.setattr(sys, "argv", [program, *args])  # where LeRobot's configs read --policy.path
    if program in ARGPARSE:
        ARGPARSE[program]().parse_args(args)
        return
    config_class = CONFIGS[program]
    if any(a.startswith("--config_path=") for a in args):  # a file an earlier documented run wrote: its
        # required fields come from there, so stand them in; the command's own flags are still checked
        args = [a for a in args if not a.startswith("--config_path=")] + ["--dataset.repo_id=from/config_path"]
    args = filter_path_args(config_class.__get_path_fields__(), args) if hasattr(config_class, "__get_path_fields__") else args
    config = draccus.parse(config_class=config_class, args=args)
    if isinstance(config, TrainPipelineConfig) and not config.resume:  # lerobot-train validates before it trains
        config.validate()
