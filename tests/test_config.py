"""Every option of every config group composes and instantiates, and ``--help`` lists what conf/ holds: a new
option is tested with no edit here (a new study too: tests/test_studies.py). The schedules are the paper's."""
import subprocess
import sys

import pytest
import torch
from hydra.utils import instantiate

from depthbench.config import SWEEPS_DIR
from tests.conftest import CONF

GROUPS = ["model", "loss", "schedule", "data", "trainer", "tracking"]
OPTIONS = [(g, p.stem) for g in GROUPS for p in sorted((CONF / g).glob("*.yaml"))]


def test_every_group_has_options():
    assert {g for g, _ in OPTIONS} == set(GROUPS)


@pytest.mark.parametrize("group,option", OPTIONS, ids=[f"{g}={o}" for g, o in OPTIONS])
def test_option_composes(make_cfg, group, option):
    cfg = make_cfg(f"{group}={option}", tiny=False)
    if "name" in cfg[group]:
        assert cfg[group].name == option
    if group == "model":
        model = instantiate(cfg.model.net)
        assert isinstance(model, torch.nn.Module)
    if group == "loss":
        loss = instantiate(cfg.loss.fn)
        assert torch.isfinite(loss(torch.ones(1, 1, 2, 2), torch.full((1, 1, 2, 2), 2.0)))


def test_defaults_follow_the_paper(make_cfg):
    cfg = make_cfg(tiny=False)
    assert (cfg.model.name, cfg.loss.name, cfg.schedule.name, cfg.subset) == ("pure", "rmse", "table1", 32)
    assert cfg.trainer.eval_every == cfg.schedule.eval_every


def test_table1_is_the_papers_table(make_cfg):
    phases = [dict(p) for p in make_cfg("schedule=table1", tiny=False).schedule.phases]
    assert phases == [
        {"start": 0, "end": 250, "lr": 1e-3, "batch_size": 4},
        {"start": 250, "end": 750, "lr": 1e-3, "batch_size": 16},
        {"start": 750, "end": 1750, "lr": 1e-4, "batch_size": 32},
    ]


def test_quick_is_table1_at_one_fiftieth(make_cfg):
    t1 = make_cfg("schedule=table1", tiny=False).schedule
    q = make_cfg("schedule=quick", tiny=False).schedule
    for a, b in zip(t1.phases, q.phases, strict=True):
        assert (a.start, a.end) == (b.start * 50, b.end * 50)
        assert (a.lr, a.batch_size) == (b.lr, b.batch_size)
    assert [e * 50 for e in q.snapshot_epochs] == list(t1.snapshot_epochs)


def test_help_lists_every_option_of_every_group():
    out = subprocess.run([sys.executable, "-m", "depthbench", "--help"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    roots = [CONF, SWEEPS_DIR]  # the package's groups and the studies' (sweeps/ on Hydra's search path)
    folders = sorted((p for root in roots for p in root.iterdir() if p.is_dir() and any(p.glob("*.yaml"))),
                     key=lambda p: p.name)
    assert {p.name for p in folders} == {*GROUPS, "experiment", "launcher"}
    groups = [line.split(":")[0] for line in out.split("== Configuration groups ==")[1].split("== Config ==")[0]
              .splitlines()[2:] if line.strip()]
    assert sorted(groups) == sorted(p.name for p in folders), "--help lists these groups and no other (no phantom)"
    for folder in folders:
        assert f"{folder.name}: {', '.join(sorted(p.stem for p in folder.glob('*.yaml')))}" in out
    assert "subset: 32" in out
    assert "--cfg job --resolve" in out  # --cfg job alone prints the interpolations unresolved


@pytest.mark.parametrize("experiment,expected", [
    ("paper_models", {"loss.name": "rmse", "schedule.name": "constant"}),
    ("paper_losses", {"model.name": "transfer", "schedule.phases.0.end": 1000}),
    ("paper_table2", {"model.name": "transfer", "schedule.name": "table1"}),
])
def test_paper_experiments_are_the_papers(make_cfg, experiment, expected):
    from omegaconf import OmegaConf

    cfg = make_cfg(f"experiment={experiment}", tiny=False, hydra_config=True)
    for key, value in expected.items():
        assert OmegaConf.select(cfg, key) == value


@pytest.mark.parametrize("path", sorted(p.relative_to(CONF).as_posix() for group in ("model", "loss", "data")
                                        for p in (CONF / group).glob("*.yaml")))
def test_each_value_of_an_option_is_written_once_in_its_yaml(path):
    """An option's values and the reason for each live in its YAML; its class states types and ranges, no defaults
    (two copies drift: TransferCNN once said pretrained="none" where its YAML said auto)."""
    import inspect

    from omegaconf import OmegaConf

    from depthbench.config.rules import option_class

    group = path.split("/")[0]
    key = {"model": "net", "loss": "fn", "data": "source"}[group]
    node = OmegaConf.load(CONF / path)[key]
    cls = option_class(node, f"{group}.{key}")
    defaulted = [n for n, p in inspect.signature(cls.__init__).parameters.items()
                 if p.default is not inspect.Parameter.empty]
    assert not defaulted, f"{cls.__name__} repeats {path}'s values as defaults of {', '.join(defaulted)}: drop them"
