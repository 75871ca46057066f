"""Regenerating a committed report uses the flags that made it: each file under reports/ opens with the command that
wrote it, and that command still parses with its writer's own parser (no renamed flag, no moved module) and writes
back to the file itself. A header that does not is listed in STALE with why, and the test fails once it is fixed,
so the list stays true."""
import argparse
import re
import runpy
import shlex
import sys
from pathlib import Path

import pytest

from depthbench.config import CONF_DIR

REPO = CONF_DIR.parent
COMMAND = re.compile(r"`((?:python -m depthbench|python -m benchmarks|python scripts/)[^`]*)`")
REPORTS = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "reports").rglob("*.md")
                 if p.name != "README.md" or p.parent.name != "reports")
# reports whose header command cannot regenerate them as they stand: rerun the command shown, then drop the line
STALE = {  # report: (what the check finds, why)
    "reports/bench/precision.md": ("writes /work/timing/precision.md", "it was copied here: rerun it with "
                                   "--out reports/bench/precision.md"),
    "reports/bench/report.md": ("No module named depthbench.report.bench",
                                "python -m depthbench.report.bench is now python -m benchmarks report"),
    "reports/quick-2x2-synthetic/README.md": ("writes reports/sweep-20261214-014812",
                                              "its --out is the sweep's own folder name; the copy was renamed"),
}
NOT_PYTHON = {"reports/tests/mutation.md": "scripts/mutation.sh", "reports/tests/suite-time.md": "bash .ci/run"}


class Parsed(Exception):
    def __init__(self, namespace: argparse.Namespace) -> None:
        super().__init__()
        self.namespace = namespace


def header_command(path: Path) -> str | None:
    """The first command of the file's opening lines (or its report's 'rebuild this report' row)."""
    head = path.read_text().splitlines()[:16]
    rebuild = [line for line in head if "rebuild this report" in line]
    found = COMMAND.findall(rebuild[0] if rebuild else "\n".join(head))
    return found[0] if found else None


def parse(command: str, monkeypatch) -> argparse.Namespace:
    """``command``'s arguments as its writer's own parser reads them; the writer stops there, before any work."""
    real = argparse.ArgumentParser.parse_args

    def stop(self, args=None, namespace=None):
        raise Parsed(real(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", stop)
    words = shlex.split(command)
    try:
        if words[:2] == ["python", "-m"]:
            monkeypatch.setattr(sys, "argv", [words[2], *words[3:]])
            runpy.run_module(words[2], run_name="__main__", alter_sys=False)
        else:
            monkeypatch.setattr(sys, "argv", words[1:])
            # as `python scripts/x.py` has it: x imports its siblings
            monkeypatch.syspath_prepend(str(REPO / "scripts"))
            runpy.run_path(str(REPO / words[1]), run_name="__main__")
    except Parsed as parsed:
        return parsed.namespace
    raise AssertionError(f"{command}: its writer never parsed its arguments")


def regenerates(report: str, monkeypatch) -> str | None:
    """None when the header's command parses and writes back to ``report``; else what is wrong."""
    command = header_command(REPO / report)
    if command is None:
        return "no command in its first lines"
    try:
        args = parse(command, monkeypatch)
    except (ImportError, SystemExit) as e:
        return f"{command}: {type(e).__name__} {e}"
    out = getattr(args, "out", None)
    if out is not None and str(out) != "-":
        target = (REPO / out).resolve()
        if target != (REPO / report).resolve() and target != (REPO / report).parent.resolve():
            return f"{command}: writes {out}"
    return None


@pytest.mark.parametrize("report", [r for r in REPORTS if r not in NOT_PYTHON])
def test_a_committed_reports_header_command_regenerates_it(report, monkeypatch):
    wrong = regenerates(report, monkeypatch)
    if report in STALE:
        assert wrong is not None, f"{report} regenerates now: drop it from STALE"
        assert STALE[report][0] in wrong, wrong
    else:
        assert wrong is None, wrong


def test_every_report_is_checked_or_named():
    assert set(NOT_PYTHON) <= set(REPORTS) and set(STALE) <= set(REPORTS)
    for report, command in NOT_PYTHON.items():
        assert command in (REPO / report).read_text().splitlines()[2], report
