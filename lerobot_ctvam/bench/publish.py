"""Where a bench's table goes: OUTPUT_DIR/<bench>/table.md with the command and machine, and with
``--docs`` the bench's section of a markdown file (between markers) plus its plots."""

import os
import platform
import re
import shutil
from importlib.metadata import version
from pathlib import Path

import torch


def cpu_name() -> str:
    """The CPU's model name with its family and model (Linux's /proc/cpuinfo; elsewhere the architecture), and
    its cores: the hosts here change between sessions, and a figure is only read against its CPU."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    fields = {key.strip(): value.strip() for key, _, value in (line.partition(":") for line in lines)}
    name = fields.get("model name", platform.machine())
    family = f" (family {fields['cpu family']} model {fields['model']})" if "cpu family" in fields and "model" in fields else ""
    return f"{name}{family}, {os.cpu_count()} cores"


def machine() -> str:
    return (f"{cpu_name()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}, "
            f"LeRobot {version('lerobot')}")


def section(name: str, command: str, table: str) -> str:
    return f"<!-- bench:{name} -->\n```bash\n{command}\n```\n\nMachine: {machine()}.\n\n{table}\n<!-- /bench:{name} -->"


def write_section(doc: Path, name: str, block: str) -> None:
    """Replace the section between `<!-- bench:name -->` markers in ``doc`` (appended if absent)."""
    text = doc.read_text() if doc.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"<!-- bench:{re.escape(name)} -->.*?<!-- /bench:{re.escape(name)} -->", re.DOTALL)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    doc.write_text(text)


def publish(bench: str, command: str, table: str, out: Path, docs: Path | None) -> list[Path]:
    """Write the table to out/table.md (its plots are in out/img); with ``docs``, also that doc's
    section and the plots into the doc's img/. Returns the files written."""
    block = section(bench, command, table)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(block + "\n")
    written = [out / "table.md"]
    if docs is not None:
        write_section(docs, bench, block)
        written.append(docs)
        for plot in sorted((out / "img").glob("*.png")):
            (docs.parent / "img").mkdir(parents=True, exist_ok=True)
            written.append(Path(shutil.copy(plot, docs.parent / "img" / plot.name)))
    return written
