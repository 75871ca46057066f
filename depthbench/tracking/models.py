"""A run's models in MLflow: logged (``log_models``: torch.export's ``pt2``, and each snapshot's weights in a copy
of it), registered with an alias (``register_model``), loaded back (``load_model``: a code-free one, unless its
code is trusted: ``code_carried``) and traced to the run that logged them (``model_origin``).

A LoggedModel is PENDING while its files are uploaded and READY once they all are; only READY ones are registered,
traced or loaded by a ``runs:/`` URI (``ready_model_uri``). One cut off on the way is marked FAILED: by the process
itself when it is interrupted, or by the resume of its run when its process was killed (``fail_pending``)."""
from __future__ import annotations

import copy
import logging
import os
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import mlflow
import mlflow.artifacts
import mlflow.models
import numpy as np
import torch
from mlflow.entities import LoggedModelStatus
from mlflow.exceptions import MlflowException
from mlflow.models import infer_signature
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.tracking.store import PARAM_LIMIT, STORE_ERRORS, auth_error, existing_store, global_uri, sqlite_path

__all__ = ["log_models", "register_model", "load_model", "code_carried", "model_origin", "TRUST_HELP", "fail_pending",
           "ready_model_uri", "FAILED_TAG"]

log = logging.getLogger(__name__)
FAILED_TAG = "depthbench.failed"  # on a LoggedModel marked FAILED: why (interrupted, or its process was killed)


def _pytorch():
    """``mlflow.pytorch``, imported where a model is logged or loaded: on import it calls ``logging.basicConfig(level=
    ERROR)``, which would silence a command's INFO and WARNING lines if it ran before the command set its logging."""
    import mlflow.pytorch

    return mlflow.pytorch


def log_models(tracker, model: torch.nn.Module, example: torch.Tensor, step: int,
               snapshots: list[tuple[str, int, dict]] = ()) -> str | None:
    """``model`` as the MLflow LoggedModel ``model`` at ``step`` of ``tracker``'s run (an open ``RunTracker``), and
    each ``(name, step, weights)`` of ``snapshots`` as one more at its step (the run's metrics at a model's step are
    linked to it, so ``search_logged_models`` ranks them); returns the final model's ``models:/`` URI, or None when
    the store refused it (the run goes on: final.pt has the weights).

    The final model goes through ``mlflow.pytorch.log_model`` with torch.export (``pt2``: a graph of aten
    operators and the weights, so loading it needs torch and mlflow but not depthbench), its signature and
    ``example`` (≥ 2 frames, so the batch size stays dynamic) as its input example. A snapshot is the same
    exported graph holding the snapshot's weights, in a copy of the final model's folder (same flavors,
    signature and requirements) without the input example: one export per run instead of one per model, and no
    multi-MB JSON example per snapshot (scripts/model_logging_cost.py measures it). Each is a CPU, fp32 copy, so
    it loads on any machine. MLflow's serving check is skipped: it reloads and reruns the model, doubling the
    cost, and the tests load the models in a fresh process instead.
    """
    tracker.flush(force=True)  # the metrics at each step must be in the store to be linked to its model
    if tracker.store_down():  # a model is not spooled: too large
        log.warning("the store is down: the models of run %s are not logged (checkpoints/final.pt, spooled, keeps "
                    "the final weights)", tracker.run_id)
        return None
    tic = time.perf_counter()
    model = copy.deepcopy(model).to("cpu", torch.float32, memory_format=torch.contiguous_format).eval()
    example = example.detach().to("cpu", torch.float32)
    name = "model"
    try:
        # a resumed run may hold some already: each logged READY by the process before is kept, not logged twice
        ready = {m.name: m for m in reversed(_models(tracker.client, tracker.experiment_id, tracker.run_id))
                 if m.status == LoggedModelStatus.READY}
        snapshots = [s for s in snapshots if s[0] not in ready]
        if name in ready:
            log.info("run %s already holds its READY model %s: not logged again", tracker.run_id, name)
            final_uri, final_location = f"models:/{ready[name].model_id}", ready[name].artifact_location
        else:
            with torch.no_grad():  # shapes and dtypes only: a forward on the meta device computes nothing
                out = copy.deepcopy(model).to("meta")(example.to("meta"))
            signature = infer_signature(example.numpy(), np.empty(tuple(out.shape), np.float32))
            # every model of the run carries its params (as the run holds them: within MLflow's cap)
            final = _log_model(tracker, name, step, _pytorch().log_model, pytorch_model=model,
                               signature=signature, input_example=example.numpy(), serialization_format="pt2",
                               validate_serving_input=False, pip_requirements=[
                                   f"torch=={torch.__version__.split('+')[0]}", f"mlflow=={mlflow.__version__}"])
            final_uri, final_location = final.model_uri, final.artifact_path
        if snapshots:
            program = torch.export.export(model, (example,), dynamic_shapes=({0: torch.export.Dim.AUTO},))
            with tempfile.TemporaryDirectory() as tmp, global_uri(tracker.uri):
                saved = mlflow.artifacts.download_artifacts(artifact_uri=final_location, dst_path=tmp)
                for name, snap_step, weights in snapshots:
                    _log_model(tracker, name, snap_step, mlflow.models.Model.log, artifact_path=None,
                               flavor=_Reweighted(saved, program, weights))
    except Exception as e:  # a store that refuses, or a model torch.export cannot trace: the run's results stand
        if (refused := auth_error(tracker.uri, e, tracker.experiment)) is not None:
            raise refused from None
        log.warning("could not log model %s of run %s (%s: %s); its weights are in the run's checkpoints/final.pt",
                    name, tracker.run_id, type(e).__name__, str(e)[:200])
        if not isinstance(e, STORE_ERRORS):  # the store answers: say on the run why it has no model
            tracker.set_tags({f"model_error.{name}": f"{type(e).__name__}: {e}"[:5000]})
        return None
    finally:
        tracker.model_seconds += time.perf_counter() - tic
    return final_uri


def _log_model(tracker, name: str, step: int, log_model, **kwargs):
    """``log_model`` (``mlflow.pytorch.log_model``, or the ``Model.log`` it calls) of one LoggedModel of this run
    at ``step``, with the run's params (as the run holds them: within MLflow's cap). It is PENDING until its files
    are all in the store, then READY; one that fails or is interrupted (Ctrl-C, SIGTERM) on the way is FAILED."""
    params = {k: v[:PARAM_LIMIT] for k, v in tracker.client.get_run(tracker.run_id).data.params.items()}
    # created here: Model.log alone would file it under the global active experiment (Default), not the run's
    logged = tracker.client.create_logged_model(tracker.experiment_id, name, source_run_id=tracker.run_id,
                                                params=params)
    try:
        with global_uri(tracker.uri):
            return log_model(name=name, model_id=logged.model_id, run_id=tracker.run_id, step=int(step), **kwargs)
    except BaseException as e:  # MLflow marks an Exception FAILED itself, not a KeyboardInterrupt
        _fail(tracker.client, logged.model_id, f"its logging stopped: {type(e).__name__}: {e}")
        raise


def _fail(client: MlflowClient, model_id: str, why: str) -> None:
    """LoggedModel ``model_id`` marked FAILED, tagged ``FAILED_TAG`` with ``why``; a store that refuses is left to
    ``fail_pending`` (the run's resume)."""
    try:
        client.finalize_logged_model(model_id, LoggedModelStatus.FAILED)
        client.set_logged_model_tags(model_id, {FAILED_TAG: why[:5000]})
    except STORE_ERRORS as e:
        log.warning("could not mark the logged model %s FAILED (%s: %s)", model_id, type(e).__name__, str(e)[:200])


def _models(client: MlflowClient, experiment_id: str, run_id: str, name: str | None = None) -> list:
    """The LoggedModels run ``run_id`` logged (named ``name``), newest first, whatever their status."""
    where = f"source_run_id = '{run_id}'" + (f" AND name = '{name}'" if name else "")
    found, token = [], None
    while True:
        page = client.search_logged_models([experiment_id], filter_string=where, page_token=token)
        found.extend(page)
        if not (token := page.token):
            return sorted(found, key=lambda m: m.creation_timestamp, reverse=True)


def _ready(client: MlflowClient, run_id: str, name: str) -> list:
    """Run ``run_id``'s READY LoggedModels named ``name``, newest first: the only ones registered, traced or
    evaluated. A PENDING one is being logged or was left by a killed process; a FAILED one never was complete."""
    return [m for m in _models(client, client.get_run(run_id).info.experiment_id, run_id, name)
            if m.status == LoggedModelStatus.READY]


def fail_pending(client: MlflowClient, experiment_id: str, run_id: str) -> list[str]:
    """Each LoggedModel of run ``run_id`` still PENDING marked FAILED; returns their ids. Called by the process that
    owns the run's configuration as it resumes it (``Checkpoints.owned``): no other process can be logging one, so
    a PENDING model is one whose process was killed while logging it."""
    stale = [m.model_id for m in _models(client, experiment_id, run_id) if m.status == LoggedModelStatus.PENDING]
    for model_id in stale:
        _fail(client, model_id, f"its process ended while logging it; run {run_id} was resumed, which logs it again")
    return stale


def ready_model_uri(model_uri: str, uri: str) -> str:
    """The URI to load for ``model_uri``: ``runs:/<id>/<name>`` becomes ``models:/<model id>`` of the run's newest
    READY model of that name (MLflow itself would take the newest of any status), a ``models:/<model id>`` is
    checked READY; registered versions (``models:/<name>@<alias>``, ``/<version>``) and other URIs are unchanged
    (``register_model`` registers READY models only). A DepthbenchError names a model that is not READY."""
    if (db := sqlite_path(uri)) is not None and not db.is_file():
        return model_uri  # MLflow would make an empty store: load_model names the missing one
    client = MlflowClient(uri)
    try:
        if model_uri.startswith("runs:/"):
            run_id, _, name = model_uri[len("runs:/"):].partition("/")
            if "/" in name or not name:
                return model_uri  # a file inside a model, or no model: MLflow's to resolve (or to refuse)
            run = client.get_run(run_id)
            every = _models(client, run.info.experiment_id, run_id, name)
            ready = [m for m in every if m.status == LoggedModelStatus.READY]
            if ready:
                return f"models:/{ready[0].model_id}"
            if every:
                raise _not_ready(model_uri, every[0])
        elif model_uri.startswith("models:/m-") and "/" not in model_uri[len("models:/"):]:
            logged = client.get_logged_model(model_uri[len("models:/"):])
            if logged.status != LoggedModelStatus.READY:
                raise _not_ready(model_uri, logged)
    except STORE_ERRORS:  # no such run or model: load_model names the URI and what to pass instead
        return model_uri
    return model_uri


def _not_ready(model_uri: str, logged) -> DepthbenchError:
    why = logged.tags.get(FAILED_TAG) or ("it is still being logged, or its process was killed while logging it"
                                          if logged.status == LoggedModelStatus.PENDING else "its logging failed")
    return DepthbenchError(
        f"{model_uri} is the logged model {logged.model_id}, which is {logged.status} rather than READY ({why}), so "
        f"its files may be incomplete: resume its run's configuration (resume=true) to log it again, or pass "
        f"another run's model.")


def register_model(uri: str, run_id: str, name: str, description: str, alias: str = "best") -> int:
    """Registers the run's newest READY logged model ``model`` as a new version of ``name`` and points ``alias`` at
    it (aliases, not the deprecated stages); returns the version number."""
    client = MlflowClient(uri)
    try:
        client.get_registered_model(name)
    except MlflowException as e:
        if e.error_code != "RESOURCE_DOES_NOT_EXIST":
            raise
        client.create_registered_model(name, description="depthbench depth models: RGB (B,3,228,304) in [0,1] "
                                                          "→ depth (B,1,55,74) in the run's units")
    models = _ready(client, run_id, "model")
    if not models:
        raise DepthbenchError(f"run {run_id} has no READY logged model named 'model' (runs before models were logged "
                              f"have only checkpoints/final.pt; a PENDING or FAILED one was cut off while it was "
                              f"logged): rerun its configuration (resume=true logs it again), or pick another run.")
    with global_uri(uri):
        version = client.create_model_version(name, models[0].model_uri, run_id=run_id, description=description,
                                              model_id=models[0].model_id)
    client.set_registered_model_alias(name, alias, version.version)
    return int(version.version)


TRUST_HELP = ("load an MLflow model even when it is pickled or carries code paths: loading such a model runs its code "
              "in this process, with your permissions, so pass it only for a model whose author you trust (a warning "
              "says what runs). Without it only a code-free torch.export (pt2) model, what every depthbench run logs, "
              "is loaded")


def load_model(model_uri: str, uri: str, trust_code: bool = False):
    """``model_uri`` of the store ``uri`` loaded with ``mlflow.pytorch.load_model`` (a torch.export module, exported
    in eval mode: BatchNorm uses its running statistics), or a DepthbenchError naming the URI.

    The model's folder is downloaded and read first (``code_carried``): a pickled model, or one with code paths,
    runs that code as it loads, so it is refused unless ``trust_code`` (``--trust-model-code``), which loads it as
    MLflow does, with a warning. A code-free one is loaded from the very files read, with MLflow's own pickle guard
    on as well (``MLFLOW_ALLOW_MODEL_CODE_EXECUTION=false``: it checks the pt2 archive holds no pickle record)."""
    existing_store(uri, f" to resolve {model_uri} in")  # MLflow would create an empty store, then find no model
    with tempfile.TemporaryDirectory(prefix="depthbench-model-") as tmp:
        local = _mlflow(model_uri, uri, mlflow.artifacts.download_artifacts, artifact_uri=model_uri, dst_path=tmp)
        carried = code_carried(Path(local))
        if trust_code:  # on stderr whatever the logging: the user asked for it
            print(f"warning: --trust-model-code: {model_uri} is loaded as MLflow loads it, "
                  + (f"and what it carries runs in this process: {'; '.join(carried)}." if carried else
                     "though it carries no code (a torch.export model): the flag changes nothing for it."),
                  file=sys.stderr)
            return _mlflow(model_uri, uri, _pytorch().load_model, model_uri)
        if carried:
            raise DepthbenchError(
                f"{model_uri} is not a code-free model, and loading it would run what it carries: "
                f"{'; '.join(carried)}. depthbench loads only torch.export models (pt2, no code paths), which every "
                f"depthbench run logs, and nothing of this one was loaded or run. Pass --trust-model-code to load it "
                f"anyway, only if you trust whoever logged it (docs/evaluate.md).")
        with _model_code_refused():
            return _mlflow(model_uri, uri, _pytorch().load_model, local)


def code_carried(folder: Path) -> list[str]:
    """What loading the MLflow model in ``folder`` would run beyond torch.export's loader, read from its files
    (``MLmodel`` as MLflow's loader reads it): its code paths (``code`` of a flavor: put first on ``sys.path``) and its
    pickle (``data/model.pth``, or a ``model_data`` file, which torch.load unpickles with the module
    ``pickle_module_info.txt`` names); [] for a code-free pt2 model. Fails closed: a folder it cannot read carries
    "an unreadable MLmodel"."""
    try:
        flavors = {name: conf for name, conf in mlflow.models.Model.load(str(folder / "MLmodel")).flavors.items()
                   if isinstance(conf, dict)}
    except Exception as e:  # MlflowException, OSError, a YAML error, a wrong shape: nothing safe to load
        return [f"an unreadable MLmodel ({type(e).__name__})"]
    found = [f"code paths ({_listing(folder, code)}), which MLflow puts first on sys.path"
             for code in sorted({str(conf["code"]) for conf in flavors.values() if conf.get("code")})]
    torch_conf = flavors.get("pytorch")
    if torch_conf is None:  # not a PyTorch model: mlflow.pytorch.load_model refuses it without running anything
        return found
    data = folder / str(torch_conf.get("model_data", "data"))
    if not data.resolve().is_relative_to(folder.resolve()):
        return [*found, f"model data outside its folder ({torch_conf.get('model_data')})"]
    if torch_conf.get("pickle_module_name"):
        found.append(f"a pickle module ({torch_conf['pickle_module_name']})")
    if data.is_file() or (data / "model.pth").exists():
        module = data / "pickle_module_info.txt"
        by = f", unpickled by {module.read_text().strip()[:100]}" if module.is_file() else ""
        found.append(f"a pickled model ({(data if data.is_file() else data / 'model.pth').relative_to(folder)}{by})")
    elif not (data / "model.pt2").is_file():
        found.append(f"no torch.export program ({data.relative_to(folder)}/model.pt2)")
    return found


def _listing(folder: Path, code: str) -> str:
    files = sorted(p.relative_to(folder).as_posix() for p in (folder / code).rglob("*") if p.is_file())
    return ", ".join(files[:5]) + (f" and {len(files) - 5} more" if len(files) > 5 else "") if files else code


@contextmanager
def _model_code_refused():
    """MLflow's own guard on for one load: it refuses pickle, and checks a pt2 archive for pickle records."""
    before = os.environ.get("MLFLOW_ALLOW_MODEL_CODE_EXECUTION")
    os.environ["MLFLOW_ALLOW_MODEL_CODE_EXECUTION"] = "false"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MLFLOW_ALLOW_MODEL_CODE_EXECUTION", None)
        else:
            os.environ["MLFLOW_ALLOW_MODEL_CODE_EXECUTION"] = before


def _mlflow(model_uri: str, uri: str, call, *args, **kwargs):
    """``call(*args, **kwargs)`` against the store ``uri``; a DepthbenchError naming ``model_uri`` when it fails."""
    try:
        with global_uri(uri):
            return call(*args, **kwargs)
    except Exception as e:  # MlflowException, OSError, a wrong flavor: all mean "not a model this store holds"
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        raise DepthbenchError(
            f"cannot load the model {model_uri} from {uri} ({type(e).__name__}: {first}): pass runs:/<run id>/model "
            f"of a FINISHED run (the UI's run page shows its id), models:/<name>@best after python -m "
            f"depthbench.report --register <name>, and --tracking-uri when the store is not ./mlflow.db."
        ) from None


def model_origin(model_uri: str, uri: str) -> dict:
    """Where a model URI that ``load_model`` resolved comes from: ``model_id`` (its LoggedModel), ``run_id`` (the run
    that logged it), and that run's ``params`` and ``tags`` (empty when unknown). ``runs:/<id>/<name>`` (its newest
    READY model), ``models:/<model id>``, ``models:/<name>@<alias>`` and ``models:/<name>/<version>`` are understood."""
    client = MlflowClient(uri)
    model_id = run_id = None
    try:
        if model_uri.startswith("runs:/"):
            run_id, _, name = model_uri[len("runs:/"):].partition("/")
            found = _ready(client, run_id, name)  # what ready_model_uri loads for it
            model_id = found[0].model_id if found else None
        elif model_uri.startswith("models:/"):
            ref = model_uri[len("models:/"):]
            if "@" in ref:
                version = client.get_model_version_by_alias(*ref.split("@", 1))
            elif "/" in ref:
                version = client.get_model_version(*ref.split("/", 1))
            else:
                version = None
                logged = client.get_logged_model(ref)
                model_id, run_id = logged.model_id, logged.source_run_id
            # a version made from a LoggedModel has source models:/<model id> (model_id may be unset)
            if version is not None:
                source = str(version.source or "")
                model_id = getattr(version, "model_id", None) or (source[len("models:/"):] if source.startswith(
                    "models:/m-") else None)
                run_id = version.run_id
        run = client.get_run(run_id) if run_id else None
    except STORE_ERRORS as e:  # the model loaded, so its origin is a record, not a reason to stop
        log.warning("cannot trace %s to the run that logged it (%s: %s)", model_uri, type(e).__name__, str(e)[:200])
        return {"model_id": model_id, "run_id": run_id, "params": {}, "tags": {}}
    return {"model_id": model_id, "run_id": run_id, "params": dict(run.data.params) if run else {},
            "tags": dict(run.data.tags) if run else {}}


class _Reweighted:
    """The ``flavor`` ``Model.log`` saves a snapshot model with: the run's final model as MLflow saved it
    (``saved``: its folder, downloaded), with ``weights`` put into ``program``, the final model's torch.export
    graph, as ``data/model.pt2``, and without the final model's input example. The graph of an exported program
    does not depend on its weights (parameters and buffers are its inputs), so this is what exporting the
    snapshot would write, at the cost of a file write."""

    __name__ = "mlflow.pytorch"  # the flavor the MLmodel names; Model.log reads it

    def __init__(self, saved: str, program, weights: dict[str, torch.Tensor]) -> None:
        self.saved, self.program, self.weights = Path(saved), program, weights
        if set(weights) != set(program.state_dict):  # e.g. tied weights: refused rather than half swapped
            raise ValueError(f"the snapshot's weights ({len(weights)}) are not the exported program's "
                             f"({len(program.state_dict)})")

    def save_model(self, path: str, mlflow_model: mlflow.models.Model) -> None:
        template = mlflow.models.Model.load(self.saved / "MLmodel")
        example = (template.saved_input_example_info or {}).get("artifact_path")
        skip = {"MLmodel", "model.pt2", example, "serving_input_example.json"}
        shutil.copytree(self.saved, path, ignore=lambda _, names: [n for n in names if n in skip])
        state = self.program.state_dict
        for k, v in self.weights.items():
            v = v.detach().to("cpu", torch.float32 if v.is_floating_point() else v.dtype).contiguous()
            state[k] = torch.nn.Parameter(v, requires_grad=False) if isinstance(state[k], torch.nn.Parameter) else v
        torch.export.save(self.program, os.path.join(path, "data", "model.pt2"))
        mlflow_model.flavors, mlflow_model.signature = template.flavors, template.signature
        mlflow_model.model_size_bytes = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
        mlflow_model.save(os.path.join(path, "MLmodel"))

