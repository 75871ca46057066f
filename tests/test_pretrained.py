"""ImageNet stem loading against checkpoints written with torchvision's exact key names and shapes.

The files hold every key of the real ``vgg19-dcbb9e9d.pth`` / ``resnet50-0676ba61.pth``; tensors
the stems do not use are stored as stride-0 views of one value, so the files stay small.
"""
import pytest
import torch

from depthbench.errors import DepthbenchError
from depthbench.models.pretrained import apply_pretrained
from depthbench.models.stems import ResNet50Stem, VGG19Stem
from tests.helpers import option, vgg19_state, resnet50_state


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt")
    vgg, res = vgg19_state(), resnet50_state()
    torch.save(vgg, folder / "vgg19-dcbb9e9d.pth")
    torch.save(res, folder / "resnet50-0676ba61.pth")
    return folder, vgg, res


def test_full_resnet50_key_set_matches_torchvision_size():
    state = resnet50_state()
    assert len(state) == 320  # torchvision's resnet50 state_dict has 320 entries
    assert sum(v.numel() for k, v in state.items() if not k.endswith("num_batches_tracked")
               and "running" not in k) == 25_557_032  # resnet50's parameter count


def test_imagenet_weights_load_into_the_stems(checkpoints):
    folder, vgg, res = checkpoints
    m = option("model", "transfer", pretrained="imagenet", checkpoint_dir=str(folder))
    assert m.backbone_weights == "imagenet"
    assert torch.equal(m.vgg.features[14].weight, vgg["features.14.weight"])
    assert torch.equal(m.resnet.layer1[0].conv2.weight, res["layer1.0.conv2.weight"])
    assert torch.equal(m.resnet.bn1.running_var, res["bn1.running_var"])


def test_imagenet_required_but_missing_names_the_files(tmp_path):
    with pytest.raises(DepthbenchError,
                       match=r"vgg19-dcbb9e9d.pth, resnet50-0676ba61.pth not found in .*checkpoint_dir"):
        option("model", "transfer", pretrained="imagenet", checkpoint_dir=str(tmp_path))


def test_auto_without_files_warns_and_stays_random(tmp_path, caplog):
    m = option("model", "transfer", pretrained="auto", checkpoint_dir=str(tmp_path))
    assert m.backbone_weights == "random"
    assert "stems stay RANDOM" in caplog.text


def test_mismatched_checkpoint_fails_loudly(tmp_path):
    bad = vgg19_state()
    bad["features.14.weight"] = torch.randn(128, 256, 3, 3)
    del bad["features.12.bias"]
    torch.save(bad, tmp_path / "vgg19-dcbb9e9d.pth")
    torch.save(resnet50_state(), tmp_path / "resnet50-0676ba61.pth")
    with pytest.raises(DepthbenchError, match=r"missing \['features.12.bias'\].*features.14.weight \(128, 256, 3, 3\)"):
        apply_pretrained({"vgg": VGG19Stem(), "resnet": ResNet50Stem()}, "imagenet", str(tmp_path))


def test_corrupt_checkpoint_says_so(tmp_path):
    (tmp_path / "vgg19-dcbb9e9d.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(DepthbenchError,
                       match=r"vgg19-dcbb9e9d.pth cannot be read \(.*download it again from "
                             r"https://download.pytorch.org/models/vgg19"):
        apply_pretrained({"vgg": VGG19Stem()}, "imagenet", str(tmp_path))


def test_bad_mode_is_named():
    with pytest.raises(DepthbenchError, match="model.net.pretrained='yes'"):
        apply_pretrained({"vgg": VGG19Stem()}, "yes")


def test_checkpoint_without_batchnorm_step_counters_loads(tmp_path):
    """torchvision files saved before PyTorch 0.4.1 have no num_batches_tracked entries."""
    res = {k: v for k, v in resnet50_state().items() if not k.endswith("num_batches_tracked")}
    torch.save(res, tmp_path / "resnet50-0676ba61.pth")
    stem = ResNet50Stem()
    apply_pretrained({"resnet": stem}, "imagenet", str(tmp_path))
    assert torch.equal(stem.conv1.weight, res["conv1.weight"])
