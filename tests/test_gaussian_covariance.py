"""One-shot covariance (Algorithm A1, Eq. 1) and the small linear-algebra kernels behind fusion."""
import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pushavoid_trl.gaussians import GaussianMapConfig, empty_map, one_shot_covariance, sigma_axial, update_map
from pushavoid_trl.gaussians.map import depth_gradient, inv3, min_eigenvalue_sym3
from pushavoid_trl.perception.camera import BETA, ETA, intrinsics_from_fovy, pixel_rays

CFG = GaussianMapConfig()


def test_eq1_coefficients_are_the_papers():
    assert CFG.eta == 4.48e-4 and CFG.beta == 6.65e-3
    d = torch.tensor([0.0, 0.5, 1.0, 2.0])
    assert torch.allclose(sigma_axial(d), 4.48e-4 * d**2 + 6.65e-3)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    d=st.floats(0.05, 3.0),
    u=st.floats(0.0, 63.99),
    v=st.floats(0.0, 39.99),
    gu=st.floats(-0.05, 0.05),
    gv=st.floats(-0.05, 0.05),
)
def test_sigma_z_along_the_viewing_ray_follows_eq1_exactly(d, u, v, gu, gv):
    K = torch.tensor(intrinsics_from_fovy(56.0, 64, 40), dtype=torch.float64)
    ray = torch.tensor([[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]], dtype=torch.float64)
    cov = one_shot_covariance(
        torch.tensor([d], dtype=torch.float64), ray, torch.tensor([[gu, gv]], dtype=torch.float64),
        K[0, 0].reshape(1), K[1, 1].reshape(1), CFG,
    )[0]
    r = ray[0] / ray[0].norm()
    sz = ETA * d * d + BETA
    assert math.isclose(float(r @ cov @ r), sz * sz, rel_tol=1e-9)
    # the viewing ray is an eigenvector: axial and lateral parts do not mix
    assert torch.allclose(cov @ r, sz * sz * r, atol=1e-12)
    assert torch.linalg.eigvalsh(cov).min() > 0


def test_lateral_sigma_is_pixel_footprint_and_widens_along_the_depth_gradient():
    K = torch.tensor(intrinsics_from_fovy(56.0, 64, 40), dtype=torch.float64)
    f = K[0, 0]
    d = torch.tensor([1.0, 1.0], dtype=torch.float64)
    ray = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    foot = d[0] / f
    grad = torch.tensor([[0.0, 0.0], [2.0 * foot, 0.0]], dtype=torch.float64)  # slope 2 along u
    cov = one_shot_covariance(d, ray, grad, K[0, 0].expand(2), K[1, 1].expand(2), CFG)
    s = CFG.lateral_scale * foot
    assert torch.isclose(cov[0, 0, 0], s * s) and torch.isclose(cov[0, 1, 1], s * s)
    assert torch.isclose(cov[1, 0, 0], s * s * (1 + 4.0))  # stretched by 1 + |g|^2 along the gradient
    assert torch.isclose(cov[1, 1, 1], s * s)  # unchanged across it


def test_depth_gradient_ignores_silhouette_edges():
    depth = torch.ones(5, 5)
    depth[:, 3:] = 3.0  # a 2 m step: an edge, not a slope
    valid = torch.ones(5, 5, dtype=torch.bool)
    g = depth_gradient(depth, valid, max_step=torch.full((5, 5), 0.1))
    assert g.abs().max() == 0
    ramp = torch.arange(5.0).repeat(5, 1) * 0.01
    g = depth_gradient(ramp + 1.0, valid, max_step=torch.full((5, 5), 0.1))
    assert torch.allclose(g[1:-1, 1:-1, 0], torch.full((3, 3), 0.01), atol=1e-6)


def test_map_gaussian_from_one_pixel_keeps_eq1_along_the_ray_in_world_frame():
    H, W = 8, 10
    K = torch.tensor(intrinsics_from_fovy(56.0, W, H), dtype=torch.float32)
    angle = 0.3
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
    pose[:3, 3] = torch.tensor([0.1, -0.2, 0.5])
    depth = torch.zeros(H, W)
    depth[3, 6] = 0.8
    probs = torch.zeros(H, W, 4)
    probs[..., 0] = 1
    probs[3, 6] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    m = update_map(empty_map((), 64), depth, probs, pose, K, CFG)
    assert int(m["valid"].sum()) == 1
    i = int(m["valid"].nonzero()[0])
    ray_c = pixel_rays(K, H, W)[3, 6].double()
    ray_w = pose[:3, :3].double() @ (ray_c / ray_c.norm())
    sz = ETA * 0.8**2 + BETA
    assert math.isclose(float(ray_w @ m["cov"][i].double() @ ray_w), sz * sz, rel_tol=1e-5)
    assert torch.allclose(m["mean"][i], pose[:3, :3] @ (ray_c.float() * 0.8) + pose[:3, 3], atol=1e-6)
    assert torch.equal(m["sem"][i], torch.tensor([0.0, 1.0, 0.0, 0.0]))


def test_closed_form_3x3_inverse_and_min_eigenvalue_match_torch_linalg():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(200, 3, 3, generator=g, dtype=torch.float64)
    spd = a @ a.transpose(-1, -2) + 1e-3 * torch.eye(3, dtype=torch.float64)
    assert torch.allclose(inv3(spd), torch.linalg.inv(spd), rtol=1e-6, atol=1e-6)
    assert torch.allclose(min_eigenvalue_sym3(spd), torch.linalg.eigvalsh(spd)[:, 0], rtol=1e-6, atol=1e-9)
    iso = torch.eye(3, dtype=torch.float64).expand(4, 3, 3) * 2.0
    assert torch.allclose(min_eigenvalue_sym3(iso), torch.full((4,), 2.0, dtype=torch.float64))
