"""The studies, one YAML each in sweeps/experiment/, and sweeps/README.md's table of them, made from those files.

A study's YAML says what it is in its header: the comment lines between ``# @package _global_`` and its command line
(``#   python -m depthbench -m experiment=<name>``); further comments may follow the command. The table's row of a study
is its name, that header, its command, its number of jobs and its expected CPU and GPU time:
``python scripts/study_cost.py --readme`` composes every job, costs it and writes the table; tests/test_studies.py
checks each row's study, header and command against the YAML and its jobs by composing them.
"""
from __future__ import annotations

import re

from depthbench.config_roots import SWEEPS_DIR
from depthbench.errors import DepthbenchError

__all__ = ["STUDIES_DIR", "README", "HEADER", "ROW", "names", "command", "description", "row", "with_table",
           "read_table"]

STUDIES_DIR = SWEEPS_DIR / "experiment"
README = SWEEPS_DIR / "README.md"
HEADER = ["| study | what | command | jobs | CPU time: EPYC · Xeon | GPU time |", "|---|---|---|---:|---:|---:|"]
ROW = re.compile(r"^\| `(?P<name>\w+)` \| (?P<what>.*) \| `(?P<command>python -m depthbench -m [^`]+)` \| "
                 r"(?P<jobs>\d+) \| (?P<cpu>[^|]+) \| (?P<gpu>[^|]+) \|$")


def names() -> list[str]:
    return sorted(p.stem for p in STUDIES_DIR.glob("*.yaml"))


def command(name: str) -> str:
    return f"python -m depthbench -m experiment={name}"


def description(name: str) -> str:
    """The header of ``sweeps/experiment/<name>.yaml``: its comment lines before its command, as one line."""
    path = STUDIES_DIR / f"{name}.yaml"
    lines = path.read_text().splitlines()
    end = next((i for i, line in enumerate(lines) if line.startswith("#") and line[1:].strip() == command(name)), None)
    if not lines or lines[0] != "# @package _global_" or end is None or end < 2 or \
            not all(line.startswith("# ") for line in lines[1:end]):
        raise DepthbenchError(f"{path} does not open with its header: '# @package _global_', then comment lines saying "
                              f"what the study is (sweeps/README.md's table shows them), then '#   {command(name)}'. "
                              f"Write those lines first (see sweeps/experiment/paper_models.yaml).")
    return " ".join(line[2:].strip() for line in lines[1:end])


def row(name: str, jobs: int, cpu: str, gpu: str) -> str:
    return f"| `{name}` | {description(name)} | `{command(name)}` | {jobs} | {cpu} | {gpu} |"


def with_table(readme: str, rows: dict[str, str]) -> str:
    """``readme`` with its table's rows replaced by ``rows`` (study → row): the studies it listed in their order, then
    the new ones by name; a study no longer in ``rows`` leaves the table."""
    listed = read_table(readme)
    lines = readme.splitlines()
    start = lines.index(HEADER[0]) + 2
    order = [*(n for n in listed if n in rows), *sorted(n for n in rows if n not in listed)]
    return "\n".join([*lines[:start], *(rows[n] for n in order), *lines[start + len(listed):]]) + "\n"


def read_table(readme: str) -> dict[str, dict[str, str]]:
    """study → its row's cells (what, command, jobs, cpu, gpu), in the order of ``readme``'s table."""
    lines = readme.splitlines()
    if HEADER[0] not in lines:
        raise DepthbenchError(f"{README} has no table of studies: its header line must read {HEADER[0]!r}.")
    table = {}
    for line in lines[lines.index(HEADER[0]) + 2:]:
        if not line.startswith("| "):
            break
        m = ROW.match(line)
        if m is None:
            raise DepthbenchError(f"{README}: a row of its table of studies does not read | `study` | what | "
                                  f"`command` | jobs | CPU time | GPU time |: {line}")
        table[m["name"]] = m.groupdict()
    return table
