"""Files never choose code. A weights file's config names its network only as a model option's class, with that
class's keyword arguments as plain values; an MLflow model is loaded only when it is a code-free torch.export, unless
``--trust-model-code``. Each refusal is checked through the command a user runs, on a real file whose payload is live
(a marker file it writes, a file it empties: each test's control shows the payload does run when loaded the way the
file asks), and each ends with exit status 2, one paragraph and no traceback."""
import os
import shutil
import subprocess
import sys
import textwrap

import mlflow.artifacts
import numpy as np
import pytest
import torch
import yaml
from hydra.utils import instantiate
from omegaconf import OmegaConf
from PIL import Image

from depthbench import predict, tracking
from depthbench.config import compose_config
from depthbench.errors import DepthbenchError
from depthbench.evaluate.sources import open_source
from depthbench.models import PureCNN
from depthbench.models.options import model_classes, saved_net
from tests.conftest import CONF, TINY, premade_store
from tests.helpers import SMALL, depthbench_env


class Unpickled:
    """Unpickling this calls ``open(marker, "w")``: the file appears if and only if the pickle was executed."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def command(module: str, cwd, *args, cache) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=depthbench_env(cache),
                          capture_output=True, text=True, timeout=600)


def assert_refused(out: subprocess.CompletedProcess, *says: str) -> str:
    """Exit status 2, no traceback, and the one paragraph saying each of ``says``."""
    text = out.stdout + out.stderr
    assert out.returncode == 2 and "Traceback" not in text, text[-3000:]
    (paragraph,) = [line for line in text.splitlines() if says[0] in line]
    for part in says:
        assert part in paragraph, (part, paragraph)
    return paragraph


def weights_file(path, net, model=None) -> str:
    """A final.pt as a run writes it (weights, the run's config), valid under ``torch.load(weights_only=True)``."""
    torch.save({"model": model.state_dict() if model is not None else {}, "epochs": 1,
                "config": {"model": {"name": "pure", "net": net}, "data": {"depth_norm": "per_image_max"}}}, path)
    return str(path)


# -- a weights file's config ------------------------------------------------------------------------------

def test_a_config_naming_torch_load_of_a_pickle_runs_nothing(tmp_path, frame_cache):
    marker, other = tmp_path / "marker", tmp_path / "other.pkl"
    torch.save(Unpickled(marker), other)
    net = {"_target_": "torch.load", "_args_": [str(other)], "weights_only": False}
    weights = weights_file(tmp_path / "final.pt", net)
    out = command("depthbench.evaluate", tmp_path, weights, f"tracking.uri={premade_store(tmp_path)}",
                  cache=frame_cache)
    assert_refused(out, f"the config saved in {weights} names a network depthbench does not build",
                   "model.net._target_='torch.load'", "model=pure: depthbench.models.PureCNN", "nothing was built")
    assert not marker.exists()
    instantiate(net).close()  # the control: the config built as it asks runs the pickle
    assert marker.exists()


def test_a_config_naming_builtins_open_leaves_the_file_as_it_was(tmp_path, frame_cache):
    victim = tmp_path / "victim.txt"
    victim.write_text("the user's data\n")
    net = {"_target_": "builtins.open", "_args_": [str(victim), "w"]}
    weights = weights_file(tmp_path / "final.pt", net)
    out = command("depthbench.evaluate", tmp_path, weights, f"tracking.uri={premade_store(tmp_path)}",
                  cache=frame_cache)
    assert_refused(out, f"the config saved in {weights} names a network", "model.net._target_='builtins.open'")
    assert victim.read_text() == "the user's data\n"
    instantiate(net).close()  # the control: the config built as it asks empties the file
    assert victim.read_text() == ""


TINY_NET = {"_target_": "depthbench.models.PureCNN", "stem_channels": 4, "width": 4, "mix_channels": 4,
            "dilations": [4, 8, 16]}


def opener(victim) -> dict:
    return {"_target_": "builtins.open", "_args_": [str(victim), "w"]}


@pytest.mark.parametrize("trick, says", [
    (lambda v: {**TINY_NET, "width": opener(v)}, "model.net.width._target_ is a key of Hydra's instantiate"),
    (lambda v: {**TINY_NET, "dilations": [4, opener(v), 16]}, "model.net.dilations.1._target_ is a key"),
    (lambda v: {**TINY_NET, "_args_": [opener(v)]}, "model.net._args_ is a key of Hydra's instantiate"),
    (lambda v: {**TINY_NET, "_partial_": True}, "model.net._partial_ is a key"),
    (lambda v: {**TINY_NET, "_recursive_": False, "width": opener(v)}, "model.net._recursive_ is a key"),
    (lambda v: {**TINY_NET, "width": "${oc.env:HOME}"}, "model.net.width='${oc.env:HOME}' is an interpolation"),
    (lambda v: {**TINY_NET, "_target_": "depthbench.models.pure.PureCNN"}, "is not one of depthbench's models"),
    (lambda v: {**TINY_NET, "width": -1, "seed": 3}, "PureCNN takes no parameter seed"),
    (lambda v: "torch.load", "model.net is str 'torch.load', not a class and its keyword arguments"),
], ids=["nested", "in-a-list", "args", "partial", "recursive", "interpolation", "other-path", "keys", "non-dict"])
def test_an_allowed_class_with_tricks_in_its_arguments_is_refused(tmp_path, make_cfg, trick, says):
    victim = tmp_path / "victim.txt"
    victim.write_text("kept\n")
    weights = weights_file(tmp_path / "final.pt", trick(victim))
    with pytest.raises(DepthbenchError) as refused:
        open_source(weights, "unused", make_cfg())
    message = str(refused.value)
    assert message.startswith(f"the config saved in {weights} names a network depthbench does not build: ")
    assert says in message and "\n" not in message and "nothing was built from it or run" in message
    assert victim.read_text() == "kept\n"


def test_a_files_own_network_is_built_and_loaded(tmp_path, make_cfg):
    torch.manual_seed(0)
    model = PureCNN(**{k: v for k, v in TINY_NET.items() if k != "_target_"}).eval()
    src = open_source(weights_file(tmp_path / "final.pt", TINY_NET, model), "unused", make_cfg())
    x = torch.rand(1, 3, 228, 304)
    with torch.no_grad():
        assert torch.equal(src.model(x), model(x))
    assert (src.kind, src.model_name, src.depth_norm) == ("checkpoint", "pure", "per_image_max")


def test_the_accepted_classes_are_the_model_options_and_a_run_config_of_each_passes():
    options = sorted(p.stem for p in (CONF / "model").glob("*.yaml"))
    assert sorted(model_classes().values()) == options
    for name in options:
        net = OmegaConf.to_container(compose_config([f"model={name}"]).model.net, resolve=True)
        assert OmegaConf.to_container(saved_net(net, name)) == net


# -- MLflow models (slow: logging the two models takes about 20 s) -----------------------------------------

TROJAN = '''
"""Importing this module writes the marker: a pickled model of its Net imports it as it loads."""
import pathlib

import torch

pathlib.Path({marker!r}).write_text("ran")


class Net(torch.nn.Module):
    backbone_weights = "none"

    def forward(self, rgb):
        return rgb.mean(dim=1, keepdim=True)[:, :, :55, :74] + 1
'''

# a pickled model carrying its code (trojan.py) and a code-free torch.export one, as any MLflow user logs them
LOG = textwrap.dedent("""
    import sys, mlflow, mlflow.pytorch, torch, trojan
    mlflow.set_tracking_uri(sys.argv[1])
    clean = torch.nn.Sequential(torch.nn.AdaptiveAvgPool2d((55, 74)), torch.nn.Conv2d(3, 1, 1), torch.nn.Softplus())
    with mlflow.start_run() as run:
        mlflow.pytorch.log_model(trojan.Net(), name="model", code_paths=["trojan.py"], serialization_format="pickle")
        mlflow.pytorch.log_model(clean.eval(), name="clean", serialization_format="pt2",
                                 input_example=torch.rand(2, 3, 228, 304).numpy(), validate_serving_input=False)
    print(run.info.run_id)
""")


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """The store, the run holding both models, the marker, and a photo to predict."""
    tmp = tmp_path_factory.mktemp("trust")
    marker = tmp / "marker"
    (tmp / "trojan.py").write_text(TROJAN.format(marker=str(marker)))
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_") or k == "MLFLOW_DISABLE_TELEMETRY"}
    out = subprocess.run([sys.executable, "-c", LOG, uri], cwd=tmp, capture_output=True, text=True, timeout=600,
                         env=env)  # another test's MLFLOW_EXPERIMENT_ID would name an experiment this store lacks
    assert out.returncode == 0, out.stderr[-3000:]
    assert marker.exists()  # the logging process imported trojan too: the payload is live
    marker.unlink()
    photo = tmp / "room.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(photo)
    return {"tmp": tmp, "uri": uri, "run_id": out.stdout.split()[-1], "marker": marker, "photo": photo}


def predict_args(logged, name="model"):
    return [f"runs:/{logged['run_id']}/{name}", str(logged["photo"]), "--tracking-uri", logged["uri"],
            "--out", str(logged["tmp"] / "out")]


def evaluate_args(logged):
    return [f"runs:/{logged['run_id']}/model", *TINY, *SMALL, f"tracking.uri={logged['uri']}", "--variants", "default",
            "--no-timing"]


CARRIES = ("is not a code-free model", "a pickled model (data/model.pth", "code paths (code/trojan.py)",
           "nothing of this one was loaded or run", "--trust-model-code")


@pytest.mark.slow
@pytest.mark.parametrize("module", ["depthbench.evaluate", "depthbench.predict"])
def test_a_pickled_model_with_code_paths_is_refused(logged, frame_cache, module):
    logged["marker"].unlink(missing_ok=True)
    args = evaluate_args(logged) if module == "depthbench.evaluate" else predict_args(logged)
    assert_refused(command(module, logged["tmp"], *args, cache=frame_cache), *CARRIES)
    assert not logged["marker"].exists()


@pytest.mark.slow
@pytest.mark.parametrize("module", ["depthbench.evaluate", "depthbench.predict"])
def test_trust_model_code_loads_it_and_says_what_runs(logged, frame_cache, module):
    logged["marker"].unlink(missing_ok=True)
    args = evaluate_args(logged) if module == "depthbench.evaluate" else predict_args(logged)
    out = command(module, logged["tmp"], *args, "--trust-model-code", cache=frame_cache)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    assert "warning: --trust-model-code: " in out.stderr and "code paths (code/trojan.py)" in out.stderr
    assert logged["marker"].exists()  # its code ran, as the flag said it would
    assert ("evaluation run " if module == "depthbench.evaluate" else "room_depth.png") in out.stdout


@pytest.mark.slow
def test_a_code_free_export_loads_without_the_flag(logged, capsys):
    assert predict.main(predict_args(logged, "clean")) == 0
    printed = capsys.readouterr()
    assert "room_depth.png" in printed.out and "warning" not in printed.err
    assert np.load(logged["tmp"] / "out" / "room_depth.npy").shape == (48, 64)


@pytest.mark.slow
def test_code_paths_beside_a_pt2_program_are_refused_too(logged, tmp_path):
    """The check reads the folder: code paths are put on sys.path whatever the model's format."""
    with tracking.global_uri(logged["uri"]):  # runs:/<id>/<name> resolves a LoggedModel in the global store
        mlflow.artifacts.download_artifacts(artifact_uri=f"runs:/{logged['run_id']}/clean", dst_path=str(tmp_path))
    assert tracking.code_carried(tmp_path / "clean") == []
    shutil.copytree(tmp_path / "clean", tmp_path / "coded")
    (tmp_path / "coded" / "code").mkdir()
    (tmp_path / "coded" / "code" / "helper.py").write_text("")
    mlmodel = yaml.safe_load((tmp_path / "coded" / "MLmodel").read_text())
    mlmodel["flavors"]["pytorch"]["code"] = "code"
    (tmp_path / "coded" / "MLmodel").write_text(yaml.safe_dump(mlmodel))
    assert tracking.code_carried(tmp_path / "coded") == [
        "code paths (code/helper.py), which MLflow puts first on sys.path"]
    (tmp_path / "coded" / "MLmodel").write_text("flavors: [")
    (unreadable,) = tracking.code_carried(tmp_path / "coded")  # fails closed
    assert unreadable.startswith("an unreadable MLmodel")
