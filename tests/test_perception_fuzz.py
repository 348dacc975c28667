"""Property-based fuzzing of the perception transforms: random depth and segmentation frames with NaN, inf,
zero, huge values and wrong dtypes. Every case gives a clear error that names the key, or a finite observation;
never a hang, never a NaN."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pushavoid_trl.gaussians import GaussianMapConfig
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.transforms import make_perception_transforms
from tests.mujoco_scene import Scene
from tests.perception_helpers import scene_tensordict

H, W = 40, 64
# float32 values exactly (hypothesis refuses an element that the array's dtype would round, e.g. 1e30)
SPECIAL = st.sampled_from([float(np.float32(v)) for v in
                           (0.0, -0.0, np.nan, np.inf, -np.inf, 1e30, -1e30, 1e-30, -1.0, 4.0, 1e6)])
DEPTH_VALUES = st.one_of(st.floats(0.0, 5.0, width=32), SPECIAL)


@pytest.fixture(scope="module")
def scene_td():
    scene = Scene()
    td = scene_tensordict(scene)
    yield scene, td
    scene.close()


def _run(scene, frames):
    chain = make_perception_transforms(scene.geom_classes, GaussianMapConfig(capacity=1024),
                                       noise=SegmenterNoise(), seed=0)
    out = None
    for td in frames:
        for t in chain:
            td = t(td)
        out = td
    return out


@settings(max_examples=25, deadline=None, derandomize=True,  # the same 25 frames on every run
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(depth=arrays(np.float32, (H, W), elements=DEPTH_VALUES),
       seg=arrays(np.int64, (H, W), elements=st.integers(-5, 40)),
       second_good=st.booleans())
def test_random_bad_frames_give_a_finite_observation(scene_td, depth, seg, second_good):
    scene, good = scene_td
    bad = good.clone()
    bad["camera", "depth"] = torch.from_numpy(depth)
    bad["camera", "segmentation"] = torch.from_numpy(seg).to(torch.int32)
    frames = [bad, good.clone()] if second_good else [good.clone(), bad]
    try:
        out = _run(scene, frames)
    except ValueError as err:  # a clear error must name what is wrong
        assert "camera" in str(err) or "segmentation" in str(err) or "geom" in str(err), str(err)
        return
    assert out["observation"].shape == (425,)
    assert torch.isfinite(out["observation"]).all()


@pytest.mark.parametrize("case", ["depth_int", "depth_bool", "seg_float", "seg_bool", "depth_shape", "seg_shape"])
def test_wrong_dtypes_and_shapes_raise_an_error_that_names_the_key(scene_td, case):
    scene, good = scene_td
    bad = good.clone()
    d, s = bad["camera", "depth"], bad["camera", "segmentation"]
    if case == "depth_int":
        bad["camera", "depth"] = (d * 1000).to(torch.int32)  # millimetres
    elif case == "depth_bool":
        bad["camera", "depth"] = d > 0
    elif case == "seg_float":
        bad["camera", "segmentation"] = s.float() + 0.5
    elif case == "seg_bool":
        bad["camera", "segmentation"] = s >= 0
    elif case == "depth_shape":
        bad["camera", "depth"] = d[:-1]
    else:
        bad["camera", "segmentation"] = s[:, :-1]
    key = "depth" if case.startswith("depth") and "shape" not in case else "camera/"
    with pytest.raises((ValueError, TypeError), match=key):
        _run(scene, [bad])


def test_float64_depth_is_accepted_and_gives_the_same_observation(scene_td):
    scene, good = scene_td
    ref = _run(scene, [good.clone()])
    d64 = good.clone()
    d64["camera", "depth"] = d64["camera", "depth"].double()
    out = _run(scene, [d64])
    assert torch.equal(out["observation"], ref["observation"])
