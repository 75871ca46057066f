"""Files never choose code. A weights file's config names its network only as a model option's class, with that
class's keyword arguments as plain values. Each refusal is checked through the command a user runs, on a real file
whose payload is live (a marker file it writes, a file it empties: each test's control shows the payload does run
when loaded the way the file asks), and each ends with exit status 2, one paragraph and no traceback."""
import subprocess
import sys

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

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
    model = PureCNN(stem_channels=4, width=4, mix_channels=4).eval()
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
