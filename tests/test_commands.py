"""Every command the README and docs/ name still runs: each one's ``--help`` exits 0 (a moved module, a renamed
subcommand or a console script that points nowhere fails here, not in a reader's shell)."""
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", REPO / "CONTRIBUTING.md", *sorted((REPO / "docs").glob("*.md")), REPO / "sweeps/README.md",
         REPO / "reports/README.md"]
MODULE = re.compile(r"python -m ((?:depthbench|benchmarks|scripts)[\w.]*)(?: ([a-z][a-z_]+))?")
SCRIPT = re.compile(r"python (scripts/\w+\.py)")
CONSOLE = re.compile(r"(?<![\w/.-])(depthbench-[a-z]+)")


def named() -> dict[tuple[str, ...], set[str]]:
    """Each command the pages name → the words they write after it (a subcommand, or an argument such as a folder)."""
    text = "\n".join(p.read_text() for p in PAGES)
    found: dict[tuple[str, ...], set[str]] = {}
    for module, word in MODULE.findall(text):
        if not module.endswith("."):
            found.setdefault(("-m", module), set()).update({word} - {""})
    for script in SCRIPT.findall(text):
        found.setdefault((script,), set())
    for console in CONSOLE.findall(text):
        found.setdefault(("console", console), set())
    return found


NAMED = named()


def help_of(argv: list[str]) -> str:
    out = subprocess.run([*argv, "--help"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0 and "Traceback" not in out.stderr, f"{' '.join(argv)} --help:\n{out.stderr[-2000:]}"
    return out.stdout


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(NAMED), ids=" ".join)
def test_each_command_the_docs_name_answers_help(command):
    """The command's ``--help``, then that of each subcommand the pages write after it: a word its help lists as a
    subcommand (``{a,b}``, or ``python -m <module> <word>``); other words are arguments (a folder, a URI)."""
    if command[0] == "console":
        path = shutil.which(command[1], path=str(Path(sys.executable).parent))
        assert path, f"{command[1]}: no such console command in this environment (pyproject.toml [project.scripts])"
        help_of([path])
        return
    argv = [sys.executable, *command]
    text = help_of(argv)
    listed = {w for group in re.findall(r"\{([\w,]+)\}", text) for w in group.split(",")}
    listed |= set(re.findall(rf"python -m {re.escape(command[-1])} \[?(\w+)", text))
    for word in sorted(NAMED[command] & listed):
        help_of([*argv, word])
