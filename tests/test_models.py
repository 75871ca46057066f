"""Models run on random input with no download: shapes, finiteness, parameter counts, names.

Every ``conf/model/*.yaml`` is tested as the runner builds it: a new model needs no edit here.
"""
import pytest
import torch

from depthbench.models import StemModel, check_model, count_parameters, has_frozen_stems
from depthbench.models.stems import ResNet50Stem, VGG19Stem
from depthbench.models.summary import layer_table, markdown_table
from depthbench.report.paper import PARAMETERS
from depthbench.runner import build
from tests.conftest import CONF
from tests.helpers import option

MODELS = sorted(p.stem for p in (CONF / "model").glob("*.yaml"))


@pytest.fixture(scope="module", params=MODELS)
def model(request):
    from depthbench.config import compose_config

    cfg = compose_config([f"model={request.param}"])
    torch.manual_seed(0)
    return check_model(build(cfg.model.net), cfg.model.net._target_)


def test_forward_shape_and_positive_depth(model):
    model.eval()
    with torch.no_grad():
        y = model(torch.rand(2, 3, 228, 304))
    assert y.shape == (2, 1, 55, 74)
    assert torch.isfinite(y).all() and (y > 0).all()
    assert model.backbone_weights in ("none", "random", "imagenet")


@pytest.mark.parametrize("name", sorted(PARAMETERS))
def test_parameter_count_within_one_percent_of_paper(name):
    from depthbench.config import compose_config

    paper = PARAMETERS[name]
    assert abs(count_parameters(build(compose_config([f"model={name}"]).model.net)) - paper) / paper < 0.01


def test_backward_reaches_trainable_parameters(model):
    model.train()
    model(torch.rand(2, 3, 228, 304)).mean().backward()
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert trainable and all(p.grad is not None and torch.isfinite(p.grad).all() for p in trainable)
    model.zero_grad(set_to_none=True)


def test_a_module_without_the_contract_is_named():
    from depthbench.errors import DepthbenchError

    with pytest.raises(DepthbenchError, match="backbone_weights.*CONTRIBUTING"):
        check_model(torch.nn.Conv2d(3, 1, 1), "torch.nn.Conv2d")


def test_stems_use_torchvision_names_and_cut_at_57x76():
    vgg, res = VGG19Stem(), ResNet50Stem()
    vgg_keys = {k for k in vgg.state_dict()}
    assert vgg_keys == {f"features.{i}.{w}" for i in (0, 2, 5, 7, 10, 12, 14) for w in ("weight", "bias")}
    res_keys = set(res.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "bn1.num_batches_tracked", "layer1.0.conv1.weight",
              "layer1.0.bn1.bias", "layer1.0.conv2.weight", "layer1.0.bn2.running_var"):
        assert k in res_keys
    assert vgg.state_dict()["features.14.weight"].shape == (256, 256, 3, 3)
    assert res.state_dict()["conv1.weight"].shape == (64, 3, 7, 7)
    x = torch.rand(1, 3, 228, 304)
    with torch.no_grad():
        assert vgg(x).shape == (1, 256, 57, 76)
        assert res.eval()(x).shape == (1, 64, 57, 76)


def test_frozen_backbone_stays_frozen_and_in_eval_mode():
    m = option("model", "transfer", freeze_backbone=True).train()
    assert not any(p.requires_grad for p in m.backbone_parameters())
    assert not m.vgg.training and not m.resnet.training and m.neck.training
    m2 = option("model", "transfer", freeze_backbone=False).train()
    assert all(p.requires_grad for p in m2.backbone_parameters()) and m2.resnet.training


def test_stem_features_path_equals_the_full_forward(model):
    if not isinstance(model, StemModel):
        assert not has_frozen_stems(model)  # the engine feeds it RGB, never cached features
        return
    model.eval()
    x = torch.rand(2, 3, 228, 304)
    with torch.no_grad():
        torch.testing.assert_close(model.forward_from_stems(model.forward_stems(x)), model(x))


def test_layer_table_matches_the_model():
    m = option("model", "pure")
    rows = layer_table(m)
    convs = [r for r in rows if r[1] == "Conv2d"]
    assert len(convs) == 9  # 8 conv layers + the output layer
    assert rows[-1][2] == (1, 55, 74)
    assert sum(r[3] for r in rows) == count_parameters(m)
    assert "**711,697**" in markdown_table(m)
