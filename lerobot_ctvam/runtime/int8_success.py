"""int8's success check: the record a checkpoint carries that its int8 graphs still solve the task.

int8 weights move a chunk's actions by about 1e-2, more than a parity bound can vouch for, so `auto` takes
`openvino_int8` only for a checkpoint whose success in the sim was measured with int8 against fp32 on the
same seeds (`ctvam-bench int8-check`, bench/int8_check.py) and stayed inside fp32's 95% interval on every
task. The record is a JSON file beside the checkpoint's weights, tied to them by a digest: new weights need
a new check. Upload it with the checkpoint to take it to the Hub.
"""

import json
from pathlib import Path

from huggingface_hub import hf_hub_download
from huggingface_hub.errors import EntryNotFoundError, HfHubHTTPError, LocalEntryNotFoundError
from torch import nn

from lerobot_ctvam.runtime.openvino_backend import weights_digest
from lerobot_ctvam.stats import wilson_interval

CHECK_FILE = "openvino_int8_check.json"


def judge(tasks: dict[str, dict[str, list[int]]]) -> tuple[bool, str]:
    """Whether int8 passed, and a line per task saying why: ``tasks[task][backend] = [successes, episodes]``
    for backends "fp32" and "int8"; int8 passes where its rate lies inside fp32's Wilson interval on every
    task."""
    passed, lines = True, []
    for task, counts in tasks.items():
        (fp32, n32), (int8, n8) = counts["fp32"], counts["int8"]
        low, high = wilson_interval(fp32, n32)
        inside = low <= int8 / n8 <= high
        passed &= inside
        lines.append(
            f"{task} {100 * int8 / n8:.1f}% ({int8}/{n8}) {'inside' if inside else 'outside'} fp32's "
            f"{100 * fp32 / n32:.1f}% [{100 * low:.1f}, {100 * high:.1f}] ({fp32}/{n32})"
        )
    return passed, "; ".join(lines)


def record(model: nn.Module, tasks: dict[str, dict[str, list[int]]], **about) -> dict:
    """The check's record for `model`'s weights (`about`: how it was run: seeds, versions, CPU)."""
    passed, summary = judge(tasks)
    return {"weights": weights_digest(model), "passed": passed, "summary": summary, "tasks": tasks, **about}


def read(pretrained_name_or_path: str | Path, revision: str | None = None) -> dict | None:
    """The record saved with a checkpoint (a local folder or a Hub repo), None where it has none."""
    path = Path(pretrained_name_or_path)
    if path.is_dir():
        file = path / CHECK_FILE
        if not file.is_file():
            return None
    else:
        try:
            file = Path(hf_hub_download(str(pretrained_name_or_path), CHECK_FILE, revision=revision))
        except (EntryNotFoundError, LocalEntryNotFoundError, HfHubHTTPError, OSError):
            return None  # no record in the repo, or the Hub out of reach: int8 is then not taken
    try:
        found = json.loads(file.read_text())
        found["weights"], found["passed"], found["summary"]  # noqa: B018
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(
            f"{file} is not an int8 success check ({type(error).__name__}: {error}); delete it or run "
            "ctvam-bench int8-check again."
        ) from error
    return found


def verdict(check: dict | None, model: nn.Module) -> tuple[bool, str]:
    """(int8 may be taken for these weights, why) from a checkpoint's record."""
    if check is None:
        return False, f"no int8 success check with this checkpoint (ctvam-bench int8-check writes {CHECK_FILE})"
    if check["weights"] != weights_digest(model):
        return False, f"its {CHECK_FILE} checked other weights (run ctvam-bench int8-check again)"
    if not check["passed"]:
        return False, f"int8 failed its success check: {check['summary']}"
    return True, f"int8 passed its success check: {check['summary']}"
