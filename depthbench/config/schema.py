"""The typed schema of the keys every option of a group shares: Hydra refuses a wrong type or an unknown key while
composing.

A model's ``net``, a loss's ``fn`` and a data source's ``source`` are not typed here: their keys are the
constructor parameters of the class their ``_target_`` names, typed and ranged in its signature
(``depthbench.config.ranges``), so a new model, loss or source is its class and its YAML. The schedule, trainer and
tracking options name their schema first in their defaults list (``- /schema_trainer``); the values and their
comments stay in ``conf/`` and no field here has a default. A field's metadata says what range of values it
takes (``min``/``gt``/``max``/``lt``: inclusive/exclusive bounds, for a list on each element; ``choices``;
``length`` of a list; ``open`` for a node whose keys are a class's keyword arguments, ``signature`` when they are
checked against that class's signature); ``depthbench.config.rules`` checks them with the rules between keys, before
any store or run is created. ``config.checked`` then converts a job's config into these dataclasses once: the record
the runner, the engine (``engine.train``) and the evaluator (``evaluation.Evaluator``) read, with no second copy of
any value. Importing this module registers the schemas: ``depthbench.__main__`` and the tests' compose fixture do it
before composing.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

__all__ = ["register", "bounds", "Config", "Model", "Loss", "Phase", "Schedule", "SearchedSchedule", "Eval", "Data",
           "Trainer", "Tracking", "SQLiteTracking", "ServerTracking", "Report", "Search", "SearchTrial"]


def _v(**rule) -> Any:
    """A field whose value comes from the YAML, with its range as metadata."""
    return field(default=MISSING, metadata=rule)


def _list(**rule) -> Any:
    return field(default=MISSING, metadata={"list": True, **rule})


def _option() -> Any:
    """An option's class node (``model.net``, ``loss.fn``, ``data.source``): open here, its keys checked by
    ``depthbench.config.rules`` against the signature of the class its ``_target_`` names."""
    return field(default=MISSING, metadata={"open": True, "signature": True})


def bounds(metadata) -> dict:
    """The range keys of a field's metadata (what ``rules`` checks and the schema test tries to break)."""
    return {k: metadata[k] for k in ("min", "gt", "max", "lt", "choices", "length") if k in metadata}


# -- model --------------------------------------------------------------------------------------------
@dataclass
class Model:
    """What every model option holds beside its ``net``, whose keys are its class's (``depthbench.config.ranges``)."""
    name: str = MISSING
    net: Dict[str, Any] = _option()
    channels_last: Optional[bool] = MISSING  # null: the precision probe measures it
    bf16_checked: bool = MISSING


# -- loss ---------------------------------------------------------------------------------------------
@dataclass
class Loss:
    name: str = MISSING
    fn: Dict[str, Any] = _option()


# -- schedule -----------------------------------------------------------------------------------------
@dataclass
class Phase:
    start: int = _v(min=0)  # contiguous from 0: a rule between keys
    end: int = _v(min=1)
    lr: float = _v(gt=0)
    batch_size: int = _v(min=1)  # ≤ subset: a rule between keys


@dataclass
class Schedule:
    name: str = MISSING
    phases: List[Phase] = MISSING
    snapshot_epochs: List[int] = _list(min=1)  # ≤ the schedule's last epoch: a rule between keys
    eval_every: int = _v(min=1)


@dataclass
class SearchedSchedule(Schedule):
    """``schedule=searched``: its phases' ends come from a fixed budget and two shares (``schedule.phase_end``)."""
    epochs: int = _v(min=3)  # one epoch at least for each of the three phases
    first: float = _v(gt=0, lt=1)
    second: float = _v(gt=0, lt=1)


# -- data ---------------------------------------------------------------------------------------------
@dataclass
class Eval:
    gt: str = _v(choices=("filled", "raw"))
    crop: str = _v(choices=("none", "eigen", "bts"))
    resolution: str = _v(choices=("output", "full"))
    median_scaling: bool = MISSING


@dataclass
class Data:
    """The keys every source shares (set in config.yaml); each source's option adds ``name`` and ``source``, whose
    keys are its class's (``depthbench.config.ranges``)."""
    input_size: List[int] = _list(min=1, length=2)
    output_size: List[int] = _list(min=1, length=2)
    depth_norm: str = _v(choices=("none", "per_image_max", "max_depth"))
    train_depth: str = _v(choices=("raw", "filled"))
    min_depth: float = _v(gt=0)  # < max_depth: a rule between keys
    max_depth: float = _v(gt=0)
    eval: Eval = MISSING
    test_limit: Optional[int] = _v(min=1)
    name: str = MISSING
    source: Dict[str, Any] = _option()


# -- trainer ------------------------------------------------------------------------------------------
@dataclass
class Trainer:
    device: str = _v(choices=("auto", "cpu", "cuda"))
    precision: str = _v(choices=("auto", "fp32", "bf16"))
    cache_dir: str = MISSING
    seed: int = _v(min=0)
    eval_every: int = _v(min=1)
    eval_batch_size: int = _v(min=1)
    snapshot_images: int = _v(min=1)
    cache_features: bool = MISSING
    feature_cache_gb: Optional[float] = _v(gt=0)  # null: half the RAM available at the start
    checkpoint_every: int = _v(min=0)  # 0: only on Ctrl-C/SIGTERM
    checkpoint_dir: Optional[str] = MISSING
    keep_freed_memory: bool = MISSING
    threads: Optional[int] = _v(min=1)
    compile: bool = MISSING
    time_inference: bool = MISSING  # speed/* of the trained model at the end of a run (evaluate/speed.py)
    # Open, not typed: its keys are the keyword arguments of whatever class ``_target_`` names (SGD has no
    # betas), so ``~trainer.optimizer.betas`` and ``+trainer.optimizer.momentum=0.9`` work; rules checks them.
    optimizer: Dict[str, Any] = field(default=MISSING, metadata={"open": True})


# -- tracking -----------------------------------------------------------------------------------------
@dataclass
class Tracking:
    """What every store option holds; ``tracking=sqlite`` and ``tracking=server`` add where the store is."""
    uri: Optional[str] = MISSING
    experiment: str = MISSING
    log_models: str = _v(choices=("snapshots", "final", "none"))
    system_metrics: bool = MISSING
    system_metrics_interval: float = _v(gt=0)
    heartbeat_interval: float = _v(gt=0)
    stale_after: float = _v(gt=0)
    tags: Dict[str, str] = field(default=MISSING, metadata={"open": True})  # the user's own keys: any name, str values


@dataclass
class SQLiteTracking(Tracking):
    uri: Optional[str] = MISSING  # null: $MLFLOW_TRACKING_URI when set, else the file db_file
    db_file: str = MISSING


@dataclass
class ServerTracking(Tracking):
    uri: str = MISSING


# -- the primary config -------------------------------------------------------------------------------
@dataclass
class Report:
    auto: bool = MISSING
    dir: str = MISSING
    register: Optional[str] = MISSING  # a model name, or null
    register_metric: str = MISSING  # a final metric the report's runs.csv holds (e.g. test_norm/abs_rel)


@dataclass
class SearchTrial:
    """Which Optuna trial a job is: set by hydra/sweeper=search for each trial it launches, all null outside a search
    (a struct of nulls rather than a null: Hydra merges the sweeper's dict override into it)."""
    storage: Optional[str] = MISSING  # the study's JournalStorage file (in the sweep dir)
    study: Optional[str] = MISSING
    number: Optional[int] = _v(min=0)


@dataclass
class Search:
    metric: str = MISSING  # a final metric (test_norm/<metric> or test_m/<metric>): a rule checks the name
    # Open, not typed: an optuna.pruners class and its keyword arguments, or null (no pruning); rules checks them
    pruner: Optional[Any] = field(default=None, metadata={"open": True})
    trial: SearchTrial = MISSING


@dataclass
class Config:
    """Top-level keys in config.yaml's order, so the composed config prints as before; groups are typed by their
    option."""
    subset: int = _v(min=1)  # ≤ the train split and ≥ every batch: rules between keys
    subset_seed: int = _v(min=0)
    resume: bool = MISSING
    data: Data = MISSING
    report: Report = MISSING
    search: Search = MISSING
    model: Model = MISSING
    loss: Loss = MISSING
    schedule: Schedule = MISSING
    trainer: Trainer = MISSING
    tracking: Any = MISSING


SCHEMAS = {
    "schema": Config,
    "schema_schedule": Schedule, "schema_schedule_searched": SearchedSchedule,
    "schema_trainer": Trainer,
    "schema_tracking_sqlite": SQLiteTracking, "schema_tracking_server": ServerTracking,
}


def register() -> None:
    """Stores every schema in Hydra's ConfigStore (top level: ``--help`` lists only the YAML options)."""
    cs = ConfigStore.instance()
    for name, node in SCHEMAS.items():
        cs.store(name=name, node=node)


register()
