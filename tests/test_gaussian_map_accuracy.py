"""GaussianMap + GaussianRender on a plain MuJoCo scene (no composer), noise off: the issue's
accuracy tests against MuJoCo's own depth and segmentation of the same camera."""
import numpy as np
import pytest
import torch

from perception_helpers import Pipeline, ground_truth_at_work_res, iou, rendered_argmax
from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig, estimate_fruit_center, update_map
from pushavoid_trl.perception.classes import FLEXIBLE, FRUIT, RIGID
from tests.mujoco_scene import FRUIT_CENTER, Scene


@pytest.fixture(scope="module")
def static_run():
    scene = Scene()
    pipe = Pipeline(scene)
    tds = [pipe.step() for _ in range(3)]
    yield scene, pipe, tds
    scene.close()


def test_rendered_depth_matches_mujoco_depth_within_1cm_median(static_run):
    scene, pipe, tds = static_run
    for td in (tds[0], tds[-1]):  # one-shot map and fused map
        full = td["render_full"]
        gt_depth, gt_cls = ground_truth_at_work_res(td, pipe.seg.segmenter, RenderConfig().work_hw)
        covered = (full[4] > 0.5) & (gt_cls > 0)
        assert covered.sum() >= 0.9 * (gt_cls > 0).sum()
        err = (full[0] - gt_depth).abs()[covered]
        assert float(err.median()) < 0.01


def test_rendered_semantic_argmax_iou_above_0_8_for_fruit_and_branches(static_run):
    scene, pipe, tds = static_run
    for td in (tds[0], tds[-1]):
        _, gt_cls = ground_truth_at_work_res(td, pipe.seg.segmenter, RenderConfig().work_hw)
        pred = rendered_argmax(td["render_full"])
        assert iou(pred, gt_cls, FRUIT) > 0.8
        assert iou(pred, gt_cls, FLEXIBLE) > 0.8
        assert iou(pred, gt_cls, RIGID) > 0.8
        branches_pred = (pred == FLEXIBLE) | (pred == RIGID)
        branches_gt = (gt_cls == FLEXIBLE) | (gt_cls == RIGID)
        assert iou(branches_pred.long(), branches_gt.long(), 1) > 0.8


def test_gaussian_obs_is_the_area_pooled_render(static_run):
    _, _, tds = static_run
    obs = tds[-1]["gaussian_obs"]
    assert obs.shape == (4, 10, 10) and torch.isfinite(obs).all()
    full = tds[-1]["render_full"]
    assert torch.allclose(obs[1:], torch.nn.functional.avg_pool2d(full[1:4], 4), atol=1e-6)


def test_fruit_centre_from_the_map_within_1cm(static_run):
    _, _, tds = static_run
    g = tds[-1]["gaussians"]
    centre, seen = estimate_fruit_center(g["mean"], g["sem"], g["opacity"], g["valid"])
    assert bool(seen)
    assert float((centre - torch.tensor(FRUIT_CENTER)).norm()) < 0.01


def test_fusing_two_views_of_the_same_surface_shrinks_the_covariance():
    scene = Scene()
    pipe = Pipeline(scene)
    first = pipe.step()["gaussians"].clone()
    scene.set_camera([0.2, 0.04, 0.53])  # second view of the same surfaces
    second = pipe.step()["gaussians"]
    fused = (second["hits"] == 2) & first["valid"]
    assert fused.sum() > 50
    det0 = torch.linalg.det(first["cov"][fused].double())
    det1 = torch.linalg.det(second["cov"][fused].double())
    assert (det1 < det0).float().mean() > 0.95
    lmax0 = torch.linalg.eigvalsh(first["cov"][fused].double())[:, -1]
    lmax1 = torch.linalg.eigvalsh(second["cov"][fused].double())[:, -1]
    assert (lmax1 <= lmax0 * (1 + 1e-6)).float().mean() > 0.95
    scene.close()


def _near_segment(points: torch.Tensor, a, b, radius: float) -> torch.Tensor:
    a = torch.tensor(a, dtype=points.dtype)
    b = torch.tensor(b, dtype=points.dtype)
    ab = b - a
    t = ((points - a) @ ab / (ab @ ab)).clamp(0, 1)
    return (points - (a + t[:, None] * ab)).norm(dim=-1) < radius


def test_a_pushed_branch_leaves_no_ghost_within_a_few_frames():
    scene = Scene()
    pipe = Pipeline(scene)
    for _ in range(3):
        pipe.step()
    seg_a, seg_b = (0.58, 0.10, 0.30), (0.58, 0.25, 0.70)  # branch_flex_1
    g = pipe.step()["gaussians"]
    old = _near_segment(g["mean"], seg_a, seg_b, 0.03) & g["valid"]
    assert old.sum() > 20
    scene.move_geom("branch_flex_1", [0.0, 0.14, 0.0])  # pushed sideways
    counts = []
    for _ in range(4):
        g = pipe.step()["gaussians"]
        moved = _near_segment(g["mean"], (0.58, 0.24, 0.30), (0.58, 0.39, 0.70), 0.03) & g["valid"]
        ghost = _near_segment(g["mean"], seg_a, seg_b, 0.03) & g["valid"] & ~moved  # the two overlap at one end
        counts.append(int(ghost.sum()))
    assert counts[-1] == 0, counts
    assert moved.sum() > 20  # the branch is mapped at its new place
    scene.close()


def test_full_map_evicts_stalest_and_counts_dropped():
    scene = Scene()
    pipe = Pipeline(scene, map_cfg=GaussianMapConfig(capacity=200))
    td = pipe.step()
    g = td["gaussians"]
    assert int(g["valid"].sum()) == 200  # a frame brings at most min(K, capacity) candidates
    assert int(g["dropped"]) == 0
    before = g.clone()
    scene.set_camera([0.2, 0.08, 0.55])  # new surface: unmatched candidates need evictions
    g = pipe.step()["gaussians"]
    assert int(g["dropped"]) > 0 and int(g["valid"].sum()) == 200
    # every append into the full map evicted exactly one Gaussian, and only stale ones (last seen
    # in frame 1) went: the re-observed ones (hits 2) all survived
    appended = (g["hits"] == 1) & (g["last_seen"] == 2)
    assert int(g["dropped"]) == int(appended.sum())
    stale_kept = (g["last_seen"] == 1) & g["valid"]
    assert int(stale_kept.sum()) + int(appended.sum()) + int((g["hits"] == 2).sum()) == 200
    assert torch.isfinite(td["gaussian_obs"]).all()
    scene.close()


def test_batched_maps_equal_single_env_runs():
    scene = Scene()
    pipe = Pipeline(scene)
    td0 = scene.tensordict()
    scene.set_camera([0.25, -0.05, 0.45])
    td1 = scene.tensordict()
    for td in (td0, td1):
        pipe.seg(td)
    cfg = GaussianMapConfig()
    from pushavoid_trl.gaussians import empty_map

    singles = [update_map(empty_map((), cfg.capacity), td["camera", "depth"], td["camera", "sem_probs"],
                          td["camera", "pose"], td["camera", "intrinsics"], cfg) for td in (td0, td1)]
    batch = torch.stack([td0, td1])
    mb = update_map(empty_map((2,), cfg.capacity), batch["camera", "depth"], batch["camera", "sem_probs"],
                    batch["camera", "pose"], batch["camera", "intrinsics"], cfg)
    for i in range(2):
        # slots may be permuted; compare the sets of valid Gaussians
        a = singles[i]["mean"][singles[i]["valid"]]
        b = mb["mean"][i][mb["valid"][i]]
        assert a.shape == b.shape
        assert torch.allclose(a[np.lexsort(a.T.numpy())], b[np.lexsort(b.T.numpy())], atol=1e-6)
    # and the renderer takes the batch of maps and cameras at once
    from pushavoid_trl.gaussians import render_gaussians

    full, cov = render_gaussians(mb["mean"], mb["cov"], mb["sem"], mb["opacity"], mb["valid"],
                                 batch["camera", "pose"], batch["camera", "intrinsics"], (40, 64))
    for i in range(2):
        m = singles[i]
        f1, _ = render_gaussians(m["mean"], m["cov"], m["sem"], m["opacity"], m["valid"],
                                 batch["camera", "pose"][i], batch["camera", "intrinsics"][i], (40, 64))
        assert (full[i] - f1).abs().max() < 1e-4, (full[i] - f1).abs().max()
    scene.close()


def test_a_static_scene_is_not_eroded_by_pruning():
    scene = Scene()
    pipe = Pipeline(scene)
    counts = [int(pipe.step()["gaussians"]["valid"].sum()) for _ in range(8)]
    td = pipe.step()
    assert min(counts) == max(counts) == int(td["gaussians"]["valid"].sum()), counts
    assert float(td["gaussians"]["opacity"][td["gaussians"]["valid"]].min()) == 1.0
    scene.close()


def test_default_noise_reaches_the_map_which_stays_stable_and_accurate():
    from pushavoid_trl.perception.segmenter import SegmenterNoise

    scene = Scene()
    pipe = Pipeline(scene, noise=SegmenterNoise())
    sizes = []
    for _ in range(10):
        td = pipe.step()
        sizes.append(int(td["gaussians", "valid"].sum()))
    g = td["gaussians"]
    assert max(sizes) <= 1.1 * sizes[0], sizes  # depth noise does not breed duplicates
    flex = g["valid"] & (g["sem"].argmax(-1) == FLEXIBLE)
    assert (g["sem"][flex][:, RIGID] > 0).float().mean() > 0.5  # the confusion is in the map, softly
    centre, seen = estimate_fruit_center(g["mean"], g["sem"], g["opacity"], g["valid"])
    assert float((centre - torch.tensor(FRUIT_CENTER)).norm()) < 0.01
    _, gt_cls = ground_truth_at_work_res(td, pipe.seg.segmenter, RenderConfig().work_hw)
    pred = rendered_argmax(td["render_full"])
    for c in (FRUIT, FLEXIBLE, RIGID):
        assert iou(pred, gt_cls, c) > 0.8
    scene.close()
