"""The evaluation protocol's pure parts, exactly: crop boxes on any grid, the checks, the tags a run records."""
import pytest
import torch

from depthbench.evaluation import CROPS, crop_mask, protocol_tags
from depthbench.config.schema import Data, Eval


def test_crops_on_the_frame_are_inclusive_boxes():
    for name, (r0, r1, c0, c1) in ((k, v) for k, v in CROPS.items() if v):
        m = crop_mask(name, (480, 640))
        rows, cols = m.any(1).nonzero().ravel(), m.any(0).nonzero().ravel()
        assert (rows.min(), rows.max(), cols.min(), cols.max()) == (r0, r1, c0, c1), name
        assert m.sum() == (r1 - r0 + 1) * (c1 - c0 + 1) and m.dtype == torch.bool


def test_crops_on_a_coarse_grid_keep_the_cells_whose_centre_is_inside():
    m = crop_mask("eigen", (48, 64))  # cells of 10x10 frame pixels, centres at 4.5, 14.5, ...
    assert m.shape == (48, 64)
    assert m.any(1).nonzero().ravel().tolist() == list(range(2, 46))  # centres 24.5 .. 454.5 within 20..459
    assert m.any(0).nonzero().ravel().tolist() == list(range(2, 62))  # centres 24.5 .. 614.5 within 24..615
    assert crop_mask("none", (3, 5)).all() and crop_mask("none", (3, 5)).shape == (3, 5)
    edge = crop_mask("bts", (480, 640))
    assert edge[45, 41] and edge[470, 600] and not edge[44, 41] and not edge[45, 40] and not edge[471, 600]


def _data(norm, **kw):
    return Data(min_depth=0.001, max_depth=10.0, depth_norm=norm, output_size=[55, 74],
                eval=Eval(**{"gt": "filled", "crop": "none", "resolution": "output", "median_scaling": False, **kw}))


@pytest.mark.parametrize("norm,scale", [("per_image_max", "each test image's own ground-truth max (oracle scale)"),
                                        ("max_depth", "fixed 10.0 m"), ("none", "metres throughout")])
def test_tags_record_the_whole_protocol(norm, scale):
    tags = protocol_tags(_data(norm, gt="raw", crop="eigen", median_scaling=True))
    assert tags == {"eval.gt": "raw", "eval.crop": "eigen", "eval.resolution": "55x74",
                    "eval.depth_range": "(0.001, 10.0) m", "eval.median_scaling": "true",
                    "eval.averaging": "per image, then mean over images", "eval.metres_scale": scale}
    full = protocol_tags(_data(norm, resolution="full"))
    assert full["eval.resolution"] == "480x640 (bilinear upsampling)" and full["eval.median_scaling"] == "false"
