"""EWA splatting geometry: a lone Gaussian lands where the pinhole model puts it, at any working size."""
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pushavoid_trl.gaussians import RenderConfig, empty_map, render_gaussians
from pushavoid_trl.perception.camera import intrinsics_from_fovy


@settings(max_examples=15, deadline=None, derandomize=True)
@given(u=st.floats(8.0, 56.0), v=st.floats(6.0, 34.0), z=st.floats(0.3, 2.0), work=st.sampled_from([(40, 40), (20, 32), (40, 64)]))
def test_single_gaussian_peaks_at_its_projection(u, v, z, work):
    K = torch.tensor(intrinsics_from_fovy(56.0, 64, 40), dtype=torch.float32)
    m = empty_map((), 4)
    m["mean"][0] = torch.tensor([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    m["cov"][0] = torch.eye(3) * 0.003**2
    m["sem"][0] = torch.tensor([0.0, 0.0, 1.0, 0.0])
    m["opacity"][0] = 1.0
    m["valid"][0] = True
    cfg = RenderConfig(work_hw=work)
    full, cover = render_gaussians(m["mean"], m["cov"], m["sem"], m["opacity"], m["valid"], torch.eye(4), K, (40, 64), cfg)
    r, c = divmod(int(cover.argmax()), work[1])
    # the peak pixel contains the projection, rescaled to the working resolution
    assert r == int(v * work[0] / 40) or abs((r + 0.5) - v * work[0] / 40) <= 0.5 + 1e-4
    assert c == int(u * work[1] / 64) or abs((c + 0.5) - u * work[1] / 64) <= 0.5 + 1e-4
    covered = cover > 1e-3
    assert torch.allclose(full[0][covered], torch.full_like(full[0][covered], z), atol=1e-5)
    assert torch.allclose(full[2][covered], cover[covered], atol=1e-6)  # all weight is flexible
    assert float(full[1].abs().max()) == 0 and float(full[3].abs().max()) == 0


def test_front_gaussian_occludes_the_one_behind():
    K = torch.tensor(intrinsics_from_fovy(56.0, 64, 40), dtype=torch.float32)
    m = empty_map((), 2)
    m["mean"][:] = torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 1.0]])
    m["cov"][:] = torch.eye(3) * 0.02**2
    m["sem"][:] = torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    m["opacity"][:] = 1.0
    m["valid"][:] = True
    full, cover = render_gaussians(m["mean"], m["cov"], m["sem"], m["opacity"], m["valid"], torch.eye(4), K, (40, 64))
    c = (20, 20)  # image centre at the 40 x 40 working resolution
    front, back = float(full[1][c]), float(full[3][c])
    assert front > 0.8
    assert back <= (1.0 - front) + 1e-6  # the back one only gets the transmitted remainder
    assert float(full[0][c]) < 0.5 + 0.5 * back / (front + back) + 1e-4  # expected depth of the composite
    # swapping the slots changes nothing: order comes from depth, not from the map layout
    m2 = m.clone()
    for k in ("mean", "sem"):
        m2[k] = m[k].flip(0)
    full2, _ = render_gaussians(m2["mean"], m2["cov"], m2["sem"], m2["opacity"], m2["valid"], torch.eye(4), K, (40, 64))
    assert torch.allclose(full, full2, atol=1e-6)
