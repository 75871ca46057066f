"""The typed schema of every config group: Hydra refuses a wrong type or an unknown key while composing.

Each YAML option names its schema first in its defaults list (``- /schema_model_pure``), so the
values and their comments stay in ``depthbench/conf/`` and no field here has a default. A field's metadata
says what range of values it takes (``min``/``gt``/``max``/``lt``: inclusive/exclusive bounds, for
a list on each element; ``choices``; ``length`` of a list, ``open`` for a node whose keys are a
class's keyword arguments); ``depthbench.rules`` checks them with
the rules between keys, before any store or run is created. Importing this module registers the
schemas: ``depthbench.__main__`` and the tests' compose fixture do it before composing.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

__all__ = ["register", "bounds"]


def _v(**rule) -> Any:
    """A field whose value comes from the YAML, with its range as metadata."""
    return field(default=MISSING, metadata=rule)


def _list(**rule) -> Any:
    return field(default=MISSING, metadata={"list": True, **rule})


def bounds(metadata) -> dict:
    """The range keys of a field's metadata (what ``rules`` checks and the schema test tries to break)."""
    return {k: metadata[k] for k in ("min", "gt", "max", "lt", "choices", "length") if k in metadata}


# -- model --------------------------------------------------------------------------------------------
@dataclass
class PureNet:
    _target_: str = MISSING
    stem_channels: int = _v(min=1)
    width: int = _v(min=1)
    mix_channels: int = _v(min=1)
    dilations: List[int] = _list(min=1)


@dataclass
class TransferNet:
    _target_: str = MISSING
    head_channels: List[int] = _list(min=1)
    valid_layer: int = _v(min=0)  # and < len(head_channels): a rule between keys
    freeze_backbone: bool = MISSING
    pretrained: str = _v(choices=("auto", "imagenet", "none"))
    checkpoint_dir: Optional[str] = MISSING


@dataclass
class EigenNet:
    _target_: str = MISSING
    stage: str = _v(choices=("joint", "coarse", "fine"))  # fine needs coarse_from: a rule between keys
    coarse_from: Optional[str] = MISSING
    dropout: float = _v(min=0, lt=1)
    coarse5_padding: List[int] = _list(min=0, max=2, length=2)


@dataclass
class Model:
    """What every model option holds; an option's own schema types its ``net`` (the field keeps its place)."""
    name: str = MISSING
    net: Any = MISSING
    channels_last: Optional[bool] = MISSING  # null: the precision probe measures it
    bf16_checked: bool = MISSING


@dataclass
class PureModel(Model):
    net: PureNet = MISSING


@dataclass
class TransferModel(Model):
    net: TransferNet = MISSING


@dataclass
class EigenModel(Model):
    net: EigenNet = MISSING


# -- loss ---------------------------------------------------------------------------------------------
@dataclass
class RMSEFn:
    _target_: str = MISSING


@dataclass
class RMSLEFn:
    _target_: str = MISSING
    eps: float = _v(gt=0)


@dataclass
class SILogFn:
    _target_: str = MISSING
    lam: float = _v(min=0, max=1)


@dataclass
class Loss:
    """What every loss option holds; an option's own schema types its ``fn``."""
    name: str = MISSING
    fn: Any = MISSING


@dataclass
class RMSELoss(Loss):
    fn: RMSEFn = MISSING


@dataclass
class RMSLELoss(Loss):
    fn: RMSLEFn = MISSING


@dataclass
class SILogLoss(Loss):
    fn: SILogFn = MISSING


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
class SyntheticSource:
    _target_: str = MISSING
    train_size: int = _v(min=1)
    test_size: int = _v(min=1)
    seed: int = _v(min=0)
    cache_dir: str = MISSING
    frame_size: List[int] = _list(min=1, length=2)


@dataclass
class NYUSource:
    _target_: str = MISSING
    path: str = MISSING
    cache_dir: str = MISSING
    chunk: int = _v(min=1)


@dataclass
class DenseDepthSource:
    _target_: str = MISSING
    path: str = MISSING
    cache_dir: str = MISSING


@dataclass
class Data:
    """The keys every source shares (set in config.yaml); each source's option adds ``name`` and ``source``."""
    input_size: List[int] = _list(min=1, length=2)
    output_size: List[int] = _list(min=1, length=2)
    depth_norm: str = _v(choices=("none", "per_image_max", "max_depth"))
    train_depth: str = _v(choices=("raw", "filled"))
    min_depth: float = _v(gt=0)  # < max_depth: a rule between keys
    max_depth: float = _v(gt=0)
    eval: Eval = MISSING
    test_limit: Optional[int] = _v(min=1)
    name: str = MISSING
    source: Any = MISSING


@dataclass
class SyntheticData(Data):
    source: SyntheticSource = MISSING


@dataclass
class NYUData(Data):
    source: NYUSource = MISSING


@dataclass
class DenseDepthData(Data):
    source: DenseDepthSource = MISSING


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
    threads: Optional[int] = _v(min=1)
    compile: bool = MISSING
    # Open, not typed: its keys are the keyword arguments of whatever class ``_target_`` names (SGD has no
    # betas), so ``~trainer.optimizer.betas`` and ``+trainer.optimizer.momentum=0.9`` work; rules checks them.
    optimizer: Dict[str, Any] = field(default=MISSING, metadata={"open": True})


# -- tracking -----------------------------------------------------------------------------------------
@dataclass
class SQLiteTracking:
    uri: Optional[str] = MISSING
    db_file: str = MISSING
    experiment: str = MISSING
    log_models: str = _v(choices=("snapshots", "final", "none"))
    system_metrics: bool = MISSING
    system_metrics_interval: float = _v(gt=0)
    tags: Dict[str, str] = field(default=MISSING, metadata={"open": True})  # the user's own keys: any name, str values


@dataclass
class ServerTracking:
    uri: str = MISSING
    experiment: str = MISSING
    log_models: str = _v(choices=("snapshots", "final", "none"))
    system_metrics: bool = MISSING
    system_metrics_interval: float = _v(gt=0)
    tags: Dict[str, str] = field(default=MISSING, metadata={"open": True})  # the user's own keys: any name, str values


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
    """Top-level keys in config.yaml's order, so the composed config prints as before; groups are typed by their option."""
    subset: int = _v(min=1)  # ≤ the train split and ≥ every batch: rules between keys
    subset_seed: int = _v(min=0)
    resume: bool = MISSING
    data: Data = MISSING
    report: Report = MISSING
    search: Search = MISSING
    model: Any = MISSING
    loss: Any = MISSING
    schedule: Schedule = MISSING
    trainer: Trainer = MISSING
    tracking: Any = MISSING


SCHEMAS = {
    "schema": Config,
    "schema_model_pure": PureModel, "schema_model_transfer": TransferModel,
    "schema_model_eigen2014": EigenModel,
    "schema_loss_rmse": RMSELoss, "schema_loss_rmsle": RMSLELoss, "schema_loss_silog": SILogLoss,
    "schema_schedule": Schedule, "schema_schedule_searched": SearchedSchedule,
    "schema_data_synthetic": SyntheticData, "schema_data_nyu": NYUData, "schema_data_nyu_csv": DenseDepthData,
    "schema_trainer": Trainer,
    "schema_tracking_sqlite": SQLiteTracking, "schema_tracking_server": ServerTracking,
}


def register() -> None:
    """Stores every schema in Hydra's ConfigStore (top level: ``--help`` lists only the YAML options)."""
    cs = ConfigStore.instance()
    for name, node in SCHEMAS.items():
        cs.store(name=name, node=node)


register()
