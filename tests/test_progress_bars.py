"""Progress bars: shown on a terminal, and gone when TQDM_DISABLE says so — also on a terminal, where tqdm's
``disable=None`` would show them anyway (it means "only when stderr is not a terminal", overriding TQDM_DISABLE)."""
import ast
import fcntl
import os
import pty
import struct
import termios
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BAR = ("from tqdm.auto import tqdm; from depthbench.console import bar_disabled\n"
       "for _ in tqdm(range(3), desc='bar-shown', disable={disable}): pass\n")


def on_a_terminal(code: str, tqdm_disable: str | None) -> str:
    """What ``code`` writes to its stderr when that is a terminal (a pty), with TQDM_DISABLE set as given (None:
    unset)."""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))  # 0 columns would hide any bar
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("TQDM_")}, "PYTHONPATH": str(ROOT),
           **({"TQDM_DISABLE": tqdm_disable} if tqdm_disable else {})}
    proc = subprocess.run([sys.executable, "-c", code], stderr=follower, stdout=subprocess.DEVNULL, env=env,
                          timeout=60)
    os.close(follower)
    out = b""
    try:
        while chunk := os.read(leader, 4096):
            out += chunk
    except OSError:  # the pty's other end is closed: all is read
        pass
    os.close(leader)
    assert proc.returncode == 0
    return out.decode(errors="replace")


@pytest.mark.parametrize("setting, shown", [("1", False), (None, True)])
def test_bars_follow_tqdm_disable_on_a_terminal(setting, shown):
    assert ("bar-shown" in on_a_terminal(BAR.format(disable="bar_disabled()"), setting)) is shown


def test_disable_none_would_show_the_bar_despite_tqdm_disable():
    """Why ``bar_disabled()``: the explicit None is what the engine passed before, and it shows the bar."""
    assert "bar-shown" in on_a_terminal(BAR.format(disable="None"), "1")


def test_every_bar_of_the_package_asks_bar_disabled():
    calls = []
    for path in (ROOT / "depthbench").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            name = isinstance(node, ast.Call) and (getattr(node.func, "id", None) or getattr(node.func, "attr", None))
            if name in ("tqdm", "trange"):  # tqdm(...), tqdm.tqdm(...), trange(...)
                disable = next((k.value for k in node.keywords if k.arg == "disable"), None)
                calls.append((path.name, ast.unparse(disable) if disable is not None else None))
    assert calls and all(d == "bar_disabled()" for _, d in calls), calls
