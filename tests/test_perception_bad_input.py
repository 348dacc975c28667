"""Bad camera input gives a defined observation (never NaN); a non-rigid pose is an error."""
import pytest
import torch

from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig, empty_map, pool_render, render_gaussians
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.transforms import GaussianMap, make_perception_transforms
from tests.mujoco_scene import Scene
from tests.perception_helpers import scene_tensordict


@pytest.fixture(scope="module")
def scene_td():
    scene = Scene()
    td = scene_tensordict(scene)
    yield scene, td
    scene.close()


def run_chain(scene, td, noise=None):
    chain = make_perception_transforms(scene.geom_classes, GaussianMapConfig(capacity=2048), noise=noise)
    for t in chain:
        td = t(td)
    return td, chain


@pytest.mark.parametrize("case", ["nan_depth", "zero_depth", "inf_negative_depth", "empty_masks"])
def test_bad_frames_give_finite_observation(scene_td, case):
    scene, good = scene_td
    td, chain = run_chain(scene, good.clone(), SegmenterNoise.off())  # a map exists already
    n_before = int(td["gaussians", "valid"].sum())
    bad = good.clone()
    if case == "nan_depth":
        bad["camera", "depth"] = torch.full_like(bad["camera", "depth"], float("nan"))
    elif case == "zero_depth":
        bad["camera", "depth"] = torch.zeros_like(bad["camera", "depth"])
    elif case == "inf_negative_depth":
        d = bad["camera", "depth"].clone()
        d[::2] = float("inf")
        d[1::2] = -1.0
        bad["camera", "depth"] = d
    else:
        bad["camera", "segmentation"] = torch.full_like(bad["camera", "segmentation"], -1)
    for t in chain:
        bad = t(bad)
    assert bad["observation"].shape == (425,)
    assert torch.isfinite(bad["observation"]).all()
    # no valid depth means no evidence: nothing added, nothing pruned
    if case != "empty_masks":
        assert int(bad["gaussians", "valid"].sum()) == n_before


def test_bad_first_frame_leaves_an_empty_map_rendering_background(scene_td):
    scene, good = scene_td
    bad = good.clone()
    bad["camera", "depth"] = torch.full_like(bad["camera", "depth"], float("nan"))
    td, _ = run_chain(scene, bad)
    assert int(td["gaussians", "valid"].sum()) == 0
    obs = td["observation"]
    assert torch.isfinite(obs).all()
    assert torch.equal(obs[:400], torch.zeros(400))  # background: depth 0 (no return), probabilities 0
    proprio = td["proprio"]
    assert proprio[11:14].abs().sum() == 0 and proprio[21] == 0  # no fruit seen
    assert proprio[15] == 1.0 and proprio[16] == 1.0  # d_rigid = d_soft = d_max


def test_empty_map_renders_background_without_nan():
    m = empty_map((3,), 128)
    pose = torch.eye(4).expand(3, 4, 4)
    K = torch.tensor([[30.0, 0, 32], [0, 30.0, 20], [0, 0, 1]]).expand(3, 3, 3)
    cfg = RenderConfig(background_depth=0.0)
    full, cover = render_gaussians(m["mean"], m["cov"], m["sem"], m["opacity"], m["valid"], pose, K, (40, 64), cfg)
    assert full.shape == (3, 4, 40, 40) and torch.equal(full, torch.zeros_like(full))
    pooled = pool_render(full, cover, cfg)
    assert pooled.shape == (3, 4, 10, 10) and torch.equal(pooled, torch.zeros_like(pooled))
    far = RenderConfig(background_depth=5.0)
    full, cover = render_gaussians(m["mean"], m["cov"], m["sem"], m["opacity"], m["valid"], pose, K, (40, 64), far)
    assert torch.equal(pool_render(full, cover, far)[:, 0], torch.full((3, 10, 10), 5.0))


@pytest.mark.parametrize("bad", ["scaled", "reflected", "nan", "bottom_row"])
def test_non_rigid_camera_pose_raises_naming_it(scene_td, bad):
    scene, good = scene_td
    td, chain = run_chain(scene, good.clone())
    pose = td["camera", "pose"].clone()
    if bad == "scaled":
        pose[:3, :3] *= 1.1
    elif bad == "reflected":
        pose[:3, 0] *= -1
    elif bad == "nan":
        pose[0, 0] = float("nan")
    else:
        pose[3, 0] = 0.5
    td["camera", "pose"] = pose
    gmap = next(t for t in chain if isinstance(t, GaussianMap))
    with pytest.raises(ValueError, match="camera/pose is not a rigid transform"):
        gmap(td)


def test_a_tensordict_of_another_batch_size_is_an_error_not_a_silent_reset(scene_td):
    scene, good = scene_td
    good = make_perception_transforms(scene.geom_classes)[0](good.clone())  # SemanticProbabilities
    gmap = GaussianMap(GaussianMapConfig(capacity=256))
    gmap(good.clone())
    with pytest.raises(ValueError, match="batch size"):
        gmap(torch.stack([good.clone(), good.clone()]))
    gmap.reset_map((2,))
    out = gmap(torch.stack([good.clone(), good.clone()]))
    assert out["gaussians", "valid"].shape == (2, 256)
