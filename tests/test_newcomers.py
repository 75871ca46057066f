"""A new model is two files, a new loss two, a new study one YAML (sweeps/README.md's row is generated from it by
``scripts/study_cost.py --readme``): added to a copy of this checkout, the existing tests pick them up and pass with no
other file edited, and they train. Their keys are checked by the new class's own signature from the first run on."""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from depthbench.config import CONF_DIR
from tests.conftest import TINY
from tests.helpers import runs

REPO = CONF_DIR.parent  # the checkout: conf/ is at its top
# the existing tests a newcomer is picked up by: model (forward, backward, export), config, rules, losses, studies
PICKED_UP = ["tests/test_models.py", "tests/test_config.py", "tests/test_rules.py", "tests/test_losses.py",
             "tests/test_mlflow_models.py::test_every_model_exports_with_a_dynamic_batch", "tests/test_studies.py"]


def _copy(old: str, new: str, *edits: tuple[str, str]) -> str:
    """``old`` with each (before, after) replaced once: a copy a newcomer makes of an existing file."""
    for before, after in edits:
        assert before in old, before
        old = old.replace(before, after, 1)
    return new + old


def newcomer_files(root: Path) -> list[Path]:
    """Writes the newcomers into the checkout at ``root``; returns the files written."""
    pure = (REPO / "depthbench/models/pure.py").read_text()
    files = {
        # a copy of PureCNN under a new name, with one more constructor parameter (dropout before the output layer)
        "depthbench/models/newcomer.py": _copy(pure, "", ("__all__ = [\"PureCNN\"]", "__all__ = [\"NewcomerCNN\"]"),
            ("class PureCNN(nn.Module):", "class NewcomerCNN(nn.Module):"),
            ("dilations: Annotated[Sequence[int], Range(min=1)]) -> None:",
             "dilations: Annotated[Sequence[int], Range(min=1)],\n"
             "                 dropout: Annotated[float, Range(min=0, lt=1)]) -> None:"),
            ("self.head = DepthHead(mix_channels)",
             "self.head = nn.Sequential(nn.Dropout2d(dropout), DepthHead(mix_channels))")),
        "conf/model/newcomer_cnn.yaml": _copy((REPO / "conf/model/pure.yaml").read_text(), "",
            ("name: pure", "name: newcomer_cnn"),
                                              ("depthbench.models.PureCNN", "depthbench.models.newcomer.NewcomerCNN"),
            ("  dilations: [4, 8, 16]\n", "  dilations: [4, 8, 16]\n  dropout: 0.2\n")),
        "depthbench/newcomer_loss.py": '''"""Masked L1 loss, scaled."""
from typing import Annotated

import torch
from torch import nn

from depthbench.losses import valid_mask
from depthbench.config.ranges import Range


class NewcomerL1Loss(nn.Module):
    def __init__(self, *, scale: Annotated[float, Range(gt=0)]) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        mask = valid_mask(target)
        diff = torch.where(mask, (pred - torch.where(mask, target, torch.zeros_like(target))).abs(), 0.0)
        return self.scale * diff.sum() / mask.sum().clamp(min=1)
''',
        "conf/loss/newcomer_l1.yaml": "name: newcomer_l1\nfn:\n  _target_: depthbench.newcomer_loss.NewcomerL1Loss\n"
                                      "  scale: 2.0\n",
        "sweeps/experiment/newcomer_study.yaml": _copy((REPO / "sweeps/experiment/paper_models.yaml").read_text(), "",
            ("experiment=paper_models", "experiment=newcomer_study"),
                                                       ("override /loss: rmse", "override /loss: newcomer_l1"),
            ("model: pure,transfer", "model: pure,newcomer_cnn")),
    }
    written = []
    for path, text in files.items():
        (root / path).write_text(text)
        written.append(root / path)
    return written


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    """A copy of this checkout with the newcomers in it."""
    root = tmp_path_factory.mktemp("newcomers") / "repo"
    shutil.copytree(REPO, root, ignore=shutil.ignore_patterns(
        ".git", "__pycache__", "reports", "docs", "outputs", "multirun", "mlflow.db", ".pytest_cache", ".venv*",
        ".cache",
        "mlartifacts", "checkpoints"))
    newcomer_files(root)
    costed = _run(root, "scripts/study_cost.py", "--readme")  # the study's row of sweeps/README.md, generated
    assert costed.returncode == 0, costed.stderr[-3000:]
    return root, costed.stdout


def _run(root: Path, *args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(root), "CI": "true", "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true"}
    return subprocess.run([sys.executable, *args], cwd=root, env={**os.environ, **env}, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_a_new_model_loss_and_study_pass_the_existing_tests(checkout):
    checkout, _ = checkout
    out = _run(checkout, "-m", "pytest", "-n", "0", "-v", "-p", "no:cacheprovider", *PICKED_UP,
               "-k", "newcomer or help_lists or every_number or readme_lists")
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-4000:]
    passed = set(re.findall(r"::(\S+) PASSED", text))
    for test in ("test_forward_shape_and_positive_depth[newcomer_cnn]", "test_backward_reaches_trainable_parameters"
                 "[newcomer_cnn]", "test_every_model_exports_with_a_dynamic_batch[newcomer_cnn]",
                 "test_option_composes[model=newcomer_cnn]", "test_option_composes[loss=newcomer_l1]",
                 "test_every_key_refuses_a_wrong_type_and_an_out_of_range_value_naming_it[model=newcomer_cnn]",
                 "test_every_key_refuses_a_wrong_type_and_an_out_of_range_value_naming_it[loss=newcomer_l1]",
                 "test_every_number_an_option_class_takes_declares_its_range", "test_never_nan[exact-newcomer_l1]",
                 "test_help_lists_every_option_of_every_group",
                 "test_readme_lists_every_study_with_its_header_and_command",
                 "test_study_composes_every_job_and_runs_one_at_smoke_size[newcomer_study]"):
        assert test in passed, (test, sorted(passed))


@pytest.mark.slow
def test_a_new_model_and_loss_train_and_their_keys_are_checked(checkout):
    checkout, _ = checkout
    out = _run(checkout, "-m", "depthbench", "model=newcomer_cnn", "loss=newcomer_l1", "model.net.dropout=0.3",
               *TINY, "trainer.precision=fp32", "model.channels_last=false")
    assert out.returncode == 0, out.stderr[-3000:]
    assert (checkout / "mlflow.db").exists()
    (run,) = runs(checkout)
    assert run.info.status == "FINISHED" and run.data.params["model.net.dropout"] == "0.3"
    assert run.data.params["loss.fn.scale"] == "2.0"
    out = _run(checkout, "-m", "depthbench", "model=newcomer_cnn", "loss=newcomer_l1", "model.net.dropout=1",
               "loss.fn.scale=0", *TINY)
    text = out.stdout + out.stderr
    assert out.returncode == 2 and "model.net.dropout=1: must be ≥ 0 and < 1" in text, text[-3000:]
    assert "loss.fn.scale=0: must be > 0" in text


@pytest.mark.slow
def test_a_study_of_a_new_model_is_costed_from_its_flop_count(checkout):
    checkout, stdout = checkout
    (row,) = [line for line in stdout.splitlines() if line.startswith("| `newcomer_study` |")]
    assert "newcomer_cnn* 8,000 / " in row and "pure 8,000 / " in row, row  # 250 epochs × 32 images each
    assert "* measured nowhere: newcomer_cnn 5.96 GFLOP forward" in stdout  # PureCNN's layers, and a dropout
    readme = [line for line in (checkout / "sweeps/README.md").read_text().splitlines() if "`newcomer_study`" in line]
    assert len(readme) == 1 and "| 2 |" in readme[0] and "PFLOP |" in readme[0], readme  # its generated row: 2 jobs
