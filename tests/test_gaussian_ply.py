"""export_ply: the semantic map as a standard 3DGS PLY, read back with plyfile (not with our own reader)."""
import numpy as np
import pytest
import torch
from plyfile import PlyData

from pushavoid_trl.gaussians import empty_map, export_ply, read_ply
from pushavoid_trl.gaussians.ply import CLASS_RGB, SH_C0

STANDARD = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3")


def random_map(n: int = 64, capacity: int = 80, seed: int = 0):
    """A padded map whose first ``n`` slots are valid, with anisotropic covariances (variances 1e-7..1e-2 m^2)
    in random orientations, and opacities from 0.01 to exactly 1 (the map's initial opacity)."""
    g = torch.Generator().manual_seed(seed)
    m = empty_map((), capacity)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    R = quat_to_matrix(q.numpy())
    var = 10.0 ** torch.empty(n, 3, dtype=torch.float64).uniform_(-7, -2, generator=g)
    cov = torch.as_tensor(R) @ torch.diag_embed(var) @ torch.as_tensor(R).transpose(1, 2)
    m["mean"][:n] = torch.randn(n, 3, generator=g)
    m["cov"][:n] = cov.float()
    m["sem"][:n] = torch.softmax(3 * torch.randn(n, 4, generator=g), -1)
    m["opacity"][:n] = torch.cat([torch.ones(2), torch.empty(n - 2).uniform_(0.01, 1.0, generator=g)])
    m["hits"][:n] = torch.randint(1, 50, (n,), generator=g)
    m["valid"][:n] = True
    return m


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """The 3DGS reference's ``build_rotation`` (w, x, y, z), normalising first as the viewers do."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def test_ply_round_trip_reconstructs_every_covariance_and_opacity(tmp_path):
    m = random_map()
    path = export_ply(m, tmp_path / "map.ply")
    v = PlyData.read(str(path))["vertex"].data
    assert all(f in v.dtype.names for f in STANDARD)
    n = int(m["valid"].sum())
    assert len(v) == n  # padding slots are not exported
    cov = m["cov"][:n].double().numpy()
    R = quat_to_matrix(np.stack([v[f"rot_{i}"] for i in range(4)], -1).astype(np.float64))
    s = np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], -1).astype(np.float64))
    recon = R @ (s[:, :, None] ** 2 * R.transpose(0, 2, 1))
    err = np.linalg.norm(recon - cov, axis=(1, 2)) / np.linalg.norm(cov, axis=(1, 2))
    assert err.max() < 1e-5, f"worst relative covariance error {err.max():.2e} at Gaussian {err.argmax()}"
    opacity = 1.0 / (1.0 + np.exp(-v["opacity"].astype(np.float64)))
    assert np.allclose(opacity, m["opacity"][:n].numpy(), atol=2e-6)
    assert np.allclose(np.stack([v["x"], v["y"], v["z"]], -1), m["mean"][:n].numpy())
    # colour: a viewer's 0.5 + C0 * f_dc is the colour of the most probable class
    rgb = 0.5 + SH_C0 * np.stack([v[f"f_dc_{i}"] for i in range(3)], -1)
    assert np.allclose(rgb, CLASS_RGB[m["sem"][:n].argmax(-1).numpy()], atol=1e-6)
    sem = np.stack([v[f"sem_{c}"] for c in ("background", "fruit", "flexible", "rigid")], -1)
    assert np.allclose(sem, m["sem"][:n].numpy()) and (v["class_id"] == m["sem"][:n].argmax(-1).numpy()).all()
    assert (v["hits"] == m["hits"][:n].numpy()).all()
    # our reader gives the same map back
    back = read_ply(path)
    assert torch.allclose(back["cov"].double(), torch.as_tensor(cov), rtol=1e-4, atol=1e-10)
    assert torch.allclose(back["opacity"], m["opacity"][:n], atol=2e-6)


def test_ply_accepts_the_pipeline_tensordict_holding_the_map(tmp_path):
    from tensordict import TensorDict

    m = random_map(5, 8)
    root = TensorDict(gaussians=m, gaussian_obs=torch.zeros(4, 10, 10))
    assert len(PlyData.read(str(export_ply(root, tmp_path / "m.ply")))["vertex"].data) == 5


def test_sh_degree_3_adds_zero_higher_order_coefficients(tmp_path):
    v = PlyData.read(str(export_ply(random_map(4, 4), tmp_path / "m.ply", sh_degree=3)))["vertex"].data
    rest = [f for f in v.dtype.names if f.startswith("f_rest_")]
    assert len(rest) == 45 and all((v[f] == 0).all() for f in rest)
    with pytest.raises(ValueError, match="sh_degree"):
        export_ply(random_map(4, 4), tmp_path / "x.ply", sh_degree=4)


def test_empty_map_writes_an_empty_but_valid_ply(tmp_path):
    path = export_ply(empty_map((), 16), tmp_path / "empty.ply")
    data = PlyData.read(str(path))
    assert len(data["vertex"].data) == 0 and "rot_0" in data["vertex"].data.dtype.names
    assert len(read_ply(path)) == 0


def test_non_positive_definite_covariance_is_named_and_writes_nothing(tmp_path):
    m = random_map(6, 8)
    m["cov"][3] = torch.diag(torch.tensor([1e-4, 1e-4, -1e-6]))
    with pytest.raises(ValueError, match=r"not positive definite at Gaussian slot\(s\) \[3\]"):
        export_ply(m, tmp_path / "bad.ply")
    m["cov"][3] = torch.zeros(3, 3)  # degenerate (flat to a point) is not PD either
    with pytest.raises(ValueError, match="not positive definite"):
        export_ply(m, tmp_path / "bad.ply")
    assert list(tmp_path.iterdir()) == []  # no partial file, no temporary left behind


def test_bad_maps_are_named(tmp_path):
    m = random_map(6, 8)
    m["mean"][2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"'mean' is not finite at Gaussian slot\(s\) \[2\]"):
        export_ply(m, tmp_path / "nan.ply")
    m = random_map(6, 8)
    m["cov"][1, 0, 2] += 1e-3  # not symmetric
    with pytest.raises(ValueError, match=r"not symmetric at Gaussian slot\(s\) \[1\]"):
        export_ply(m, tmp_path / "asym.ply")
    with pytest.raises(ValueError, match=r"unbatched"):
        export_ply(empty_map((2,), 8), tmp_path / "batched.ply")
    with pytest.raises(KeyError, match="cov"):
        export_ply(random_map(3, 4).exclude("cov"), tmp_path / "nocov.ply")
    # an invalid slot may hold anything: it is not exported
    m = random_map(6, 8)
    m["cov"][7] = -torch.eye(3)
    assert len(PlyData.read(str(export_ply(m, tmp_path / "ok.ply")))["vertex"].data) == 6
